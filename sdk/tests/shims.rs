//! The generated shims as a C host would call them, including the ways a careless host misuses them.

use core::ffi::{c_char, CStr};
use reverie_sdk::author::{Inputs, OutTensor};
use reverie_sdk::*;

struct Doubler;

impl Explorer for Doubler {
    const META: Meta = Meta {
        id: c"org.reverie.test.doubler",
        version: c"1.0.0",
        name: c"doubler",
        description: c"reward = 2 * feat[..., 0]",
        inputs: &[c"feat"],
        extra_flags: 0,
    };
    const HAS_REWARD: bool = true;

    fn create(config_toml: &str, _dims: &RvExplorerDims) -> PluginResult<Self> {
        author::expect_empty_config(config_toml, "doubler")?;
        Ok(Self)
    }
    fn train(&mut self, _inputs: &Inputs<'_>) -> PluginResult<Vec<(String, f64)>> {
        Ok(vec![(
            "a_metric_name_that_is_much_longer_than_the_forty_seven_bytes_allowed".into(),
            1.5,
        )])
    }
    fn reward(&mut self, inputs: &Inputs<'_>, out: &mut OutTensor<'_>) -> PluginResult<()> {
        let (shape, feat) = inputs.f32("feat")?;
        let d = shape[2] as usize;
        for (o, row) in out.data.iter_mut().zip(feat.chunks(d)) {
            *o = 2.0 * row[0];
        }
        Ok(())
    }
}

reverie_sdk::export_plugins!(explorer: Doubler);

fn vtable() -> &'static RvExplorerVtable {
    let mut v = 0;
    let entry =
        unsafe { rv_plugin_entry(RV_ABI_VERSION, &mut v).as_ref() }.expect("entry for ABI 1");
    assert_eq!((v, entry.plugin_count), (RV_ABI_VERSION, 1));
    let d = unsafe { &*entry.plugins };
    assert_eq!(d.flags, RV_CAP_REWARD);
    assert_eq!(unsafe { CStr::from_ptr(*d.inputs) }, c"feat");
    unsafe { &*(d.vtable as *const RvExplorerVtable) }
}

fn tensor(shape: &[i64], data: *mut f32) -> RvTensor {
    let mut t = RvTensor {
        struct_size: core::mem::size_of::<RvTensor>() as u32,
        dtype: RV_DTYPE_F32,
        rank: shape.len() as u32,
        device: RV_DEVICE_CPU,
        shape: [0; RV_MAX_RANK],
        data: data.cast(),
    };
    t.shape[..shape.len()].copy_from_slice(shape);
    t
}

#[test]
fn entry_refuses_other_versions_but_reports_its_own() {
    let mut v = 0;
    assert!(unsafe { rv_plugin_entry(2, &mut v) }.is_null());
    assert_eq!(v, RV_ABI_VERSION);
    assert!(!unsafe { rv_plugin_entry(RV_ABI_VERSION, core::ptr::null_mut()) }.is_null());
}

#[test]
fn shims_survive_null_and_malformed_arguments() {
    let vt = vtable();
    let create = vt.create.unwrap();
    let dims = RvExplorerDims::default();
    let mut err = [0 as c_char; 64];
    // NULL out_instance, and a config error truncated into a small buffer.
    let st = unsafe {
        create(
            core::ptr::null(),
            core::ptr::null(),
            &dims,
            core::ptr::null_mut(),
            err.as_mut_ptr(),
            err.len(),
        )
    };
    assert_eq!(st, RV_ERR_INVALID_ARGUMENT);
    assert_eq!(
        unsafe { CStr::from_ptr(err.as_ptr()) }.to_str().unwrap(),
        "out_instance is NULL"
    );
    let mut inst: *mut RvInstance = core::ptr::null_mut();
    let st = unsafe {
        create(
            core::ptr::null(),
            c"x = 1\ny = \"a value long enough to overflow the error buffer\"".as_ptr(),
            &dims,
            &mut inst,
            err.as_mut_ptr(),
            err.len(),
        )
    };
    assert_eq!(st, RV_ERR_CONFIG);
    assert!(inst.is_null(), "out parameter untouched on error");
    assert_eq!(unsafe { CStr::from_ptr(err.as_ptr()) }.to_bytes().len(), 63);
    // A message of two-byte characters cut at every buffer size stays valid UTF-8.
    for cap in 1..80 {
        let mut small = vec![0 as c_char; cap];
        let st = unsafe {
            create(
                core::ptr::null(),
                c"y = \"\u{e9}\u{e9}\u{e9}\u{e9}\u{e9}\u{e9}\u{e9}\u{e9}\u{e9}\u{e9}\u{e9}\u{e9}\u{e9}\u{e9}\"".as_ptr(),
                &dims,
                &mut inst,
                small.as_mut_ptr(),
                cap,
            )
        };
        assert_eq!(st, RV_ERR_CONFIG);
        let msg = unsafe { CStr::from_ptr(small.as_ptr()) };
        assert!(
            msg.to_str().is_ok(),
            "cut inside a character at capacity {cap}: {msg:?}"
        );
        assert!(
            msg.to_bytes().len() + 1 >= cap.saturating_sub(1),
            "cut too short at {cap}"
        );
    }

    assert_eq!(
        unsafe {
            create(
                core::ptr::null(),
                c"".as_ptr(),
                &dims,
                &mut inst,
                err.as_mut_ptr(),
                err.len(),
            )
        },
        RV_OK
    );
    let last_error = |i| {
        unsafe { CStr::from_ptr((vt.last_error.unwrap())(i)) }
            .to_str()
            .unwrap()
            .to_owned()
    };

    // Metrics: names are truncated to fit, count respects capacity.
    let mut items = [RvMetric {
        name: [0; RV_METRIC_NAME_LEN],
        value: 0.0,
    }; 1];
    let mut m = RvMetrics {
        struct_size: 24,
        capacity: 1,
        count: 0,
        items: items.as_mut_ptr(),
    };
    assert_eq!(
        unsafe { (vt.train.unwrap())(inst, core::ptr::null(), &mut m) },
        RV_OK
    );
    assert_eq!(m.count, 1);
    let name = unsafe { CStr::from_ptr(items[0].name.as_ptr()) };
    assert_eq!(name.to_bytes().len(), RV_METRIC_NAME_LEN - 1);

    // A tensor list whose data pointer is NULL, and a rank beyond the limit.
    let mut out = [0f32; 2];
    let out_t = tensor(&[1, 2], out.as_mut_ptr());
    let name = c"feat";
    let mut bad = RvNamedTensor {
        name: name.as_ptr(),
        tensor: tensor(&[1, 2, 3], core::ptr::null_mut()),
    };
    let list = RvTensorList {
        struct_size: 16,
        count: 1,
        items: &bad,
    };
    assert_eq!(
        unsafe { (vt.reward.unwrap())(inst, &list, &out_t) },
        RV_ERR_INVALID_ARGUMENT
    );
    assert!(
        last_error(inst).contains("`feat`: data is NULL"),
        "{}",
        last_error(inst)
    );
    bad.tensor.rank = 9;
    let list = RvTensorList {
        struct_size: 16,
        count: 1,
        items: &bad,
    };
    assert_eq!(
        unsafe { (vt.reward.unwrap())(inst, &list, &out_t) },
        RV_ERR_INVALID_ARGUMENT
    );
    assert!(
        last_error(inst).contains("rank 9 exceeds 6"),
        "{}",
        last_error(inst)
    );

    // A good call.
    let mut feat = [1.0f32, 9.0, 9.0, 3.0, 9.0, 9.0];
    let good = RvNamedTensor {
        name: name.as_ptr(),
        tensor: tensor(&[1, 2, 3], feat.as_mut_ptr()),
    };
    let list = RvTensorList {
        struct_size: 16,
        count: 1,
        items: &good,
    };
    assert_eq!(unsafe { (vt.reward.unwrap())(inst, &list, &out_t) }, RV_OK);
    assert_eq!(out, [2.0, 6.0]);

    // NULL instances.
    assert_eq!(
        unsafe { (vt.train.unwrap())(core::ptr::null_mut(), core::ptr::null(), &mut m) },
        RV_ERR_INVALID_ARGUMENT
    );
    assert_eq!(last_error(core::ptr::null()), "instance is NULL");
    unsafe { (vt.destroy.unwrap())(core::ptr::null_mut()) };
    unsafe { (vt.destroy.unwrap())(inst) };
    assert!(vt.relabel.is_none() && vt.reward_vjp.is_none() && vt.save.is_none());
}

#[test]
fn action_checks_name_the_problem() {
    assert!(author::check_action(&[0.0, 1.0], 2).is_ok());
    assert_eq!(
        author::check_action(&[0.0], 2).unwrap_err().message,
        "action has 1 values, this env takes 2"
    );
    let e = author::check_action(&[0.0, f32::INFINITY], 2).unwrap_err();
    assert_eq!(
        (e.status, e.message.as_str()),
        (RV_ERR_NON_FINITE, "action[1] is inf")
    );
    assert_eq!(
        author::check_action(&[-1.01, 0.0], 2).unwrap_err().message,
        "action[0] = -1.01 is outside [-1, 1]"
    );
}
