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

/// A skill explorer whose `train` panics, to see what a poisoned instance answers.
struct Skilled;

impl Explorer for Skilled {
    const META: Meta = Meta {
        id: c"org.reverie.test.skilled",
        version: c"1.0.0",
        name: c"skilled",
        description: c"4 skills; train panics",
        inputs: &[],
        extra_flags: 0,
    };
    const HAS_CONTEXT: bool = true;

    fn create(_config_toml: &str, _dims: &RvExplorerDims) -> PluginResult<Self> {
        Ok(Self)
    }
    fn train(&mut self, _inputs: &Inputs<'_>) -> PluginResult<Vec<(String, f64)>> {
        panic!("skilled train")
    }
    fn context_dim(&self) -> u32 {
        4
    }
}

/// A planner that always returns zeros, to see the shims check the host's structs.
struct Zero;

impl Planner for Zero {
    const META: Meta = Meta {
        id: c"org.reverie.test.zero",
        version: c"1.0.0",
        name: c"zero",
        description: c"plans zeros",
        inputs: &[],
        extra_flags: 0,
    };
    fn create(_config_toml: &str, _spec: &PlannerSpec) -> PluginResult<Self> {
        Ok(Self)
    }
    fn reset(&mut self) -> PluginResult<()> {
        Ok(())
    }
    fn plan(&mut self, _model: &Model<'_>, _explore: bool, action: &mut [f32]) -> PluginResult<()> {
        action.fill(0.0);
        Ok(())
    }
}

reverie_sdk::export_plugins!(explorer: Doubler, explorer: Skilled, planner: Zero);

/// The vtable of the library's explorer `i` (0: Doubler, 1: Skilled).
fn vtable_of(i: usize) -> &'static RvExplorerVtable {
    let mut v = 0;
    let entry =
        unsafe { rv_plugin_entry(RV_ABI_VERSION, &mut v).as_ref() }.expect("entry for ABI 1");
    assert_eq!((v, entry.plugin_count), (RV_ABI_VERSION, 3));
    let d = unsafe { &*entry.plugins.add(i) };
    unsafe { &*(d.vtable as *const RvExplorerVtable) }
}

fn vtable() -> &'static RvExplorerVtable {
    let vt = vtable_of(0);
    let d = unsafe { &*rv_plugin_entry(RV_ABI_VERSION, core::ptr::null_mut()) };
    let d = unsafe { &*d.plugins };
    assert_eq!(d.flags, RV_CAP_REWARD);
    assert_eq!(unsafe { CStr::from_ptr(*d.inputs) }, c"feat");
    vt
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
    // Metrics with no items behind a capacity, or an unstamped struct, are refused by name.
    let mut no_items = RvMetrics {
        items: core::ptr::null_mut(),
        ..m
    };
    assert_eq!(
        unsafe { (vt.train.unwrap())(inst, core::ptr::null(), &mut no_items) },
        RV_ERR_INVALID_ARGUMENT
    );
    assert_eq!(last_error(inst), "metrics.items is NULL but capacity is 1");
    let mut unstamped = RvMetrics {
        struct_size: 3,
        ..m
    };
    assert_eq!(
        unsafe { (vt.train.unwrap())(inst, core::ptr::null(), &mut unstamped) },
        RV_ERR_ABI
    );
    assert!(
        last_error(inst).starts_with("metrics: struct_size 3 is smaller than the 24 bytes"),
        "{}",
        last_error(inst)
    );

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

    // An unstamped list, and one whose items are NULL.
    let list = RvTensorList {
        struct_size: 3,
        count: 1,
        items: &bad,
    };
    assert_eq!(
        unsafe { (vt.reward.unwrap())(inst, &list, &out_t) },
        RV_ERR_ABI
    );
    assert!(
        last_error(inst).starts_with("inputs: struct_size 3"),
        "{}",
        last_error(inst)
    );
    let list = RvTensorList {
        struct_size: 16,
        count: 2,
        items: core::ptr::null(),
    };
    assert_eq!(
        unsafe { (vt.reward.unwrap())(inst, &list, &out_t) },
        RV_ERR_INVALID_ARGUMENT
    );
    assert_eq!(last_error(inst), "inputs: items is NULL but count is 2");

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

#[test]
fn a_poisoned_instance_reports_no_context() {
    let vt = vtable_of(1);
    let dims = RvExplorerDims::default();
    let mut inst: *mut RvInstance = core::ptr::null_mut();
    let st = unsafe {
        (vt.create.unwrap())(
            core::ptr::null(),
            core::ptr::null(),
            &dims,
            &mut inst,
            core::ptr::null_mut(),
            0,
        )
    };
    assert_eq!(st, RV_OK);
    let context_dim = vt.context_dim.unwrap();
    assert_eq!(unsafe { context_dim(inst) }, 4);
    let train = vt.train.unwrap();
    assert_eq!(
        unsafe { train(inst, core::ptr::null(), core::ptr::null_mut()) },
        RV_ERR_PANIC
    );
    // Poisoned: every call fails, and the context size is 0 (no context), not the plugin's.
    assert_eq!(unsafe { context_dim(inst) }, 0);
    let last = unsafe { CStr::from_ptr((vt.last_error.unwrap())(inst)) };
    assert!(
        last.to_str()
            .unwrap()
            .contains("panicked in an earlier call"),
        "{last:?}"
    );
    assert_eq!(unsafe { context_dim(core::ptr::null()) }, 0);
    unsafe { (vt.destroy.unwrap())(inst) };
}

#[test]
fn planner_shims_refuse_unstamped_specs_and_models() {
    let entry = unsafe { &*rv_plugin_entry(RV_ABI_VERSION, core::ptr::null_mut()) };
    let d = unsafe { &*entry.plugins.add(2) };
    assert_eq!(d.kind, RV_KIND_PLANNER);
    let vt = unsafe { &*(d.vtable as *const RvPlannerVtable) };
    let (low, high) = ([-1.0f32; 2], [1.0f32; 2]);
    let mut spec = RvPlannerSpec {
        struct_size: 3,
        action_dim: 2,
        seed: 0,
        action_low: low.as_ptr(),
        action_high: high.as_ptr(),
    };
    let mut err = [0 as c_char; 128];
    let mut inst: *mut RvInstance = core::ptr::null_mut();
    let create = |spec: &RvPlannerSpec, inst: &mut *mut RvInstance, err: &mut [c_char]| unsafe {
        (vt.create.unwrap())(
            core::ptr::null(),
            core::ptr::null(),
            spec,
            inst,
            err.as_mut_ptr(),
            err.len(),
        )
    };
    assert_eq!(create(&spec, &mut inst, &mut err), RV_ERR_ABI);
    let msg = unsafe { CStr::from_ptr(err.as_ptr()) }.to_str().unwrap();
    assert!(
        msg.starts_with("spec: struct_size 3 is smaller than the 32 bytes"),
        "{msg}"
    );
    assert!(inst.is_null());
    spec.struct_size = core::mem::size_of::<RvPlannerSpec>() as u32;
    assert_eq!(create(&spec, &mut inst, &mut err), RV_OK);
    // A model stamped smaller than ABI 1's fields (before `budget_ns`) is refused; one that
    // predates `budget_ns` is served.
    let mut model = RvModel {
        struct_size: 8,
        action_dim: 2,
        model_data: core::ptr::null_mut(),
        evaluate: None,
        policy_rollout: None,
        budget_ns: 0,
    };
    let mut action = [9.0f32; 2];
    let plan = vt.plan.unwrap();
    assert_eq!(
        unsafe { plan(inst, &model, RV_PLAN_EVAL, action.as_mut_ptr()) },
        RV_ERR_ABI
    );
    let last = unsafe { CStr::from_ptr((vt.last_error.unwrap())(inst)) };
    assert!(
        last.to_str()
            .unwrap()
            .starts_with("model: struct_size 8 is smaller than the"),
        "{last:?}"
    );
    assert_eq!(action, [9.0; 2], "nothing written on refusal");
    model.struct_size = core::mem::offset_of!(RvModel, budget_ns) as u32;
    assert_eq!(
        unsafe { plan(inst, &model, RV_PLAN_EVAL, action.as_mut_ptr()) },
        RV_OK
    );
    assert_eq!(action, [0.0; 2]);
    unsafe { (vt.destroy.unwrap())(inst) };
}
