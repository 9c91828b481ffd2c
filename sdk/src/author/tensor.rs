//! Safe views over the ABI's tensor structs, checked once at the boundary.

use super::{PluginError, PluginResult};
use crate::abi::*;
use core::ffi::CStr;

/// A validated, borrowed input tensor.
#[derive(Debug, Clone, Copy)]
pub struct TensorRef<'a> {
    /// Dimensions.
    pub shape: &'a [i64],
    /// The elements.
    pub data: TensorData<'a>,
}

/// The elements of a [`TensorRef`].
#[derive(Debug, Clone, Copy)]
pub enum TensorData<'a> {
    /// `RV_DTYPE_F32`.
    F32(&'a [f32]),
    /// `RV_DTYPE_U8`.
    U8(&'a [u8]),
}

impl<'a> TensorRef<'a> {
    /// The f32 elements, or an error naming `what`.
    pub fn f32(&self, what: &str) -> PluginResult<&'a [f32]> {
        match self.data {
            TensorData::F32(d) => Ok(d),
            TensorData::U8(_) => Err(PluginError::invalid(format!(
                "tensor `{what}` is u8, expected f32"
            ))),
        }
    }
}

/// Checks a raw view and returns its shape and element count.
fn checked_shape<'a>(t: &'a RvTensor, what: &str) -> PluginResult<(&'a [i64], usize)> {
    if (t.struct_size as usize) < core::mem::size_of::<RvTensor>() {
        return Err(PluginError::new(
            RV_ERR_ABI,
            format!(
                "tensor `{what}`: struct_size {} is too small",
                t.struct_size
            ),
        ));
    }
    if t.rank as usize > RV_MAX_RANK {
        return Err(PluginError::invalid(format!(
            "tensor `{what}`: rank {} exceeds {RV_MAX_RANK}",
            t.rank
        )));
    }
    if t.device != RV_DEVICE_CPU {
        return Err(PluginError::invalid(format!(
            "tensor `{what}`: device {} is not the CPU",
            t.device
        )));
    }
    let shape = &t.shape[..t.rank as usize];
    let mut n: usize = 1;
    for &d in shape {
        if d < 0 {
            return Err(PluginError::invalid(format!(
                "tensor `{what}`: negative dimension in {shape:?}"
            )));
        }
        n = n
            .checked_mul(d as usize)
            .ok_or_else(|| PluginError::invalid(format!("tensor `{what}`: {shape:?} overflows")))?;
    }
    if n > 0 && t.data.is_null() {
        return Err(PluginError::invalid(format!(
            "tensor `{what}`: data is NULL for shape {shape:?}"
        )));
    }
    Ok((shape, n))
}

/// # Safety
/// `t.data` must point to `product(shape)` elements of `t.dtype`, valid for `'a`.
pub(crate) unsafe fn tensor_ref<'a>(t: &'a RvTensor, what: &str) -> PluginResult<TensorRef<'a>> {
    let (shape, n) = checked_shape(t, what)?;
    let data = match t.dtype {
        RV_DTYPE_F32 if n == 0 => TensorData::F32(&[]),
        RV_DTYPE_U8 if n == 0 => TensorData::U8(&[]),
        // SAFETY (both arms): `data` is non-NULL (checked_shape) and holds n elements of the
        // dtype for 'a, as the caller promised.
        RV_DTYPE_F32 => {
            let d = unsafe { core::slice::from_raw_parts(t.data as *const f32, n) };
            // A NaN reaching a plugin's arithmetic (a k-NN's comparisons, say) breaks it in
            // ways it cannot name; the host's tensors are finite, so one that is not is refused.
            if let Some(i) = d.iter().position(|v| !v.is_finite()) {
                return Err(PluginError::new(
                    RV_ERR_NON_FINITE,
                    format!(
                        "tensor `{what}`: element {i} is {}; inputs must be finite",
                        d[i]
                    ),
                ));
            }
            TensorData::F32(d)
        }
        RV_DTYPE_U8 => {
            TensorData::U8(unsafe { core::slice::from_raw_parts(t.data as *const u8, n) })
        }
        d => {
            return Err(PluginError::invalid(format!(
                "tensor `{what}`: unknown dtype {d}"
            )))
        }
    };
    Ok(TensorRef { shape, data })
}

/// A host-allocated f32 output the plugin fills.
#[derive(Debug)]
pub struct OutTensor<'a> {
    /// Dimensions the host allocated.
    pub shape: &'a [i64],
    /// The elements to write.
    pub data: &'a mut [f32],
}

/// # Safety
/// `t.data` must point to `product(shape)` writable f32s, valid and unaliased for `'a`.
pub(crate) unsafe fn out_tensor<'a>(t: &'a RvTensor, what: &str) -> PluginResult<OutTensor<'a>> {
    let (shape, n) = checked_shape(t, what)?;
    if t.dtype != RV_DTYPE_F32 {
        return Err(PluginError::invalid(format!("output `{what}` must be f32")));
    }
    let data: &mut [f32] = if n == 0 {
        &mut []
    } else {
        // SAFETY: non-NULL (checked_shape); n writable, unaliased f32s for 'a (the caller).
        unsafe { core::slice::from_raw_parts_mut(t.data as *mut f32, n) }
    };
    Ok(OutTensor { shape, data })
}

/// Named input tensors of one call.
#[derive(Debug)]
pub struct Inputs<'a> {
    items: Vec<(&'a str, TensorRef<'a>)>,
}

impl<'a> Inputs<'a> {
    /// # Safety
    /// `list` must be NULL or a valid list whose items and data live for `'a`.
    pub(crate) unsafe fn from_raw(list: *const RvTensorList) -> PluginResult<Self> {
        // SAFETY: NULL or a valid list for 'a (the caller).
        let Some(list) = (unsafe { list.as_ref() }) else {
            return Ok(Self { items: Vec::new() });
        };
        // SAFETY: as above.
        let raw = unsafe { list_items(list, "inputs") }?;
        let mut items = Vec::with_capacity(raw.len());
        for (i, nt) in raw.iter().enumerate() {
            // SAFETY: the list's names and data are valid for 'a (the caller).
            let name = unsafe { name_of(nt, i) }?;
            items.push((name, unsafe { tensor_ref(&nt.tensor, name) }?));
        }
        Ok(Self { items })
    }

    /// Builds inputs from already-validated parts (for tests of plugin logic in Rust).
    pub fn from_parts(items: Vec<(&'a str, TensorRef<'a>)>) -> Self {
        Self { items }
    }

    /// The tensor named `name`, if present.
    pub fn get(&self, name: &str) -> Option<TensorRef<'a>> {
        self.items.iter().find(|(n, _)| *n == name).map(|(_, t)| *t)
    }

    /// The f32 tensor named `name`, or an error that names it.
    pub fn f32(&self, name: &str) -> PluginResult<(&'a [i64], &'a [f32])> {
        let t = self
            .get(name)
            .ok_or_else(|| PluginError::invalid(format!("missing input tensor `{name}`")))?;
        Ok((t.shape, t.f32(name)?))
    }

    /// Names in call order.
    pub fn names(&self) -> impl Iterator<Item = &'a str> + '_ {
        self.items.iter().map(|(n, _)| *n)
    }
}

/// Checks that a host struct's `struct_size` covers the whole struct the SDK reads (each such
/// struct has had all its fields since ABI version 1), naming `what`.
pub(crate) fn check_stamp<S>(struct_size: u32, what: &str) -> PluginResult<()> {
    let need = core::mem::size_of::<S>();
    if (struct_size as usize) < need {
        return Err(PluginError::new(
            RV_ERR_ABI,
            format!("{what}: struct_size {struct_size} is smaller than the {need} bytes of its struct; set it with sizeof"),
        ));
    }
    Ok(())
}

/// The items of a host tensor list, its stamp and pointer checked.
///
/// # Safety
/// `list.items` must be NULL or point to `list.count` named tensors valid for `'a`.
pub(crate) unsafe fn list_items<'a>(
    list: &'a RvTensorList,
    what: &str,
) -> PluginResult<&'a [RvNamedTensor]> {
    check_stamp::<RvTensorList>(list.struct_size, what)?;
    if list.count == 0 {
        return Ok(&[]);
    }
    if list.items.is_null() {
        return Err(PluginError::invalid(format!(
            "{what}: items is NULL but count is {}",
            list.count
        )));
    }
    // SAFETY: non-NULL, `count` items valid for 'a (the caller).
    Ok(unsafe { core::slice::from_raw_parts(list.items, list.count as usize) })
}

/// # Safety
/// `nt.name` must be NULL or a NUL-terminated string valid for the borrow of `nt`.
pub(crate) unsafe fn name_of(nt: &RvNamedTensor, index: usize) -> PluginResult<&str> {
    if nt.name.is_null() {
        return Err(PluginError::invalid(format!(
            "tensor #{index} has a NULL name"
        )));
    }
    // SAFETY: non-NULL and NUL-terminated (the caller).
    unsafe { CStr::from_ptr(nt.name) }
        .to_str()
        .map_err(|_| PluginError::invalid(format!("tensor #{index} has a name that is not UTF-8")))
}
