//! Checked reads from HDF5 files that may be damaged or hostile. Every value
//! this crate takes from a file passes through here:
//!
//! - booleans are read as raw bytes, never as a Rust `bool`, and must be 0 or 1;
//! - strings and link names must be valid UTF-8;
//! - a dataset's declared shape is multiplied out with checked arithmetic and
//!   compared with [`MAX_ELEMENTS`] and with the bytes the file really stores
//!   for it before anything is allocated;
//! - types are classified with HDF5's own class queries first, so that the
//!   `hdf5` crate never decodes names stored inside a type (enum members,
//!   compound fields), which it assumes to be UTF-8;
//! - only hard links are followed when listing a group, so a file cannot make
//!   a reader open other files.
//!
//! Errors are [`DatasetError`] variants naming the file and the object
//! (`index/success of demo_3`, `data/demo_0/actions`).
use std::path::Path;

use hdf5::dataset::Layout;
use hdf5::types::{TypeDescriptor, VarLenUnicode};
use hdf5::{H5Type, LinkType, Location};
use hdf5_sys::h5t::{H5T_class_t, H5Tdetect_class, H5Tget_class};

use crate::error::Ctx;
use crate::{DatasetError, Result};

/// Most elements one dataset may declare (2^31); a larger shape is refused unread.
pub const MAX_ELEMENTS: u64 = 1 << 31;

/// The highest compression ratio assumed for chunked data: deflate's limit is
/// 1032:1, so a chunked dataset may declare at most this many times the bytes
/// it stores. Contiguous and compact data must be stored in full.
pub(crate) const MAX_COMPRESSION: u64 = 1032;

/// What a value must be stored as.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Want {
    /// An integer or floating-point number.
    Number,
    /// HDF5's boolean enum (what `bool` and numpy's bool map to) or an integer.
    Flag,
    /// A string.
    Text,
}

impl Want {
    fn describe(self) -> &'static str {
        match self {
            Want::Number => "a number",
            Want::Flag => "a boolean (or an integer 0 or 1)",
            Want::Text => "a string",
        }
    }
}

/// One byte of HDF5's boolean enum (FALSE = 0, TRUE = 1), read verbatim:
/// unlike a Rust `bool` it may hold any byte, which is then checked.
#[repr(transparent)]
#[derive(Debug, Clone, Copy)]
struct BoolByte(u8);

// SAFETY: `BoolByte` is a single byte, exactly the storage of the 1-byte enum
// that `TypeDescriptor::Boolean` describes, and every byte is a valid `u8`.
unsafe impl H5Type for BoolByte {
    fn type_descriptor() -> TypeDescriptor {
        TypeDescriptor::Boolean
    }
}

/// Whether a value is stored as HDF5's boolean enum (read as [`BoolByte`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stored {
    BoolEnum,
    Other,
}

/// Checks that a dataset's or attribute's type is what `want` accepts.
fn check_type(c: &hdf5::Container, want: Want, path: &Path, object: &str) -> Result<Stored> {
    let dtype = c.dtype().ctx(path, &format!("read the type of {object}"))?;
    let id = dtype.id();
    // SAFETY: `id` names a datatype kept open by `dtype`; both calls only
    // inspect it, under the library lock the `hdf5` crate uses.
    let (class, has_enum) = hdf5::sync::sync(|| unsafe {
        (
            H5Tget_class(id),
            H5Tdetect_class(id, H5T_class_t::H5T_ENUM) > 0,
        )
    });
    let wrong = || DatasetError::WrongType {
        path: path.to_path_buf(),
        object: object.to_string(),
        expected: want.describe(),
    };
    if has_enum {
        // Only the exact boolean enum is accepted (compared by HDF5, so its
        // member names are never decoded on our side).
        return if want == Want::Flag && class == H5T_class_t::H5T_ENUM && dtype.is::<bool>() {
            Ok(Stored::BoolEnum)
        } else {
            Err(wrong())
        };
    }
    let ok = match want {
        Want::Number => matches!(class, H5T_class_t::H5T_INTEGER | H5T_class_t::H5T_FLOAT),
        Want::Flag => class == H5T_class_t::H5T_INTEGER,
        Want::Text => class == H5T_class_t::H5T_STRING,
    };
    if ok {
        Ok(Stored::Other)
    } else {
        Err(wrong())
    }
}

/// `object attribute name`, or `attribute name` on the root group.
fn attr_label(object: &str, name: &str) -> String {
    if object.is_empty() {
        format!("attribute {name}")
    } else {
        format!("{object} attribute {name}")
    }
}

/// Opens scalar attribute `name` of `loc` (`object` names `loc` in messages,
/// empty for the root group); returns it with its label.
fn scalar_attr(
    loc: &Location,
    name: &str,
    path: &Path,
    object: &str,
) -> Result<(hdf5::Attribute, String)> {
    let label = attr_label(object, name);
    let names = loc
        .attr_names()
        .ctx(path, &format!("list the attributes of {label}"))?;
    if !names.iter().any(|n| n == name) {
        return Err(DatasetError::Missing {
            path: path.to_path_buf(),
            object: label,
        });
    }
    let a = loc.attr(name).ctx(path, &format!("open {label}"))?;
    let space = a.space().ctx(path, &format!("read the shape of {label}"))?;
    if !space.is_scalar() {
        return Err(DatasetError::BadShape {
            path: path.to_path_buf(),
            object: label,
            shape: space.shape().iter().map(|&d| d as u64).collect(),
            problem: "is not a scalar".into(),
        });
    }
    Ok((a, label))
}

/// Reads a numeric scalar attribute (HDF5 converts between number types).
pub(crate) fn attr_num<T: H5Type>(
    loc: &Location,
    name: &str,
    path: &Path,
    object: &str,
) -> Result<T> {
    let (a, label) = scalar_attr(loc, name, path, object)?;
    check_type(&a, Want::Number, path, &label)?;
    a.read_scalar::<T>().ctx(path, &format!("read {label}"))
}

/// Reads a boolean scalar attribute: one byte that must be 0 or 1.
pub(crate) fn attr_bool(loc: &Location, name: &str, path: &Path, object: &str) -> Result<bool> {
    let (a, label) = scalar_attr(loc, name, path, object)?;
    let v = match check_type(&a, Want::Flag, path, &label)? {
        Stored::BoolEnum => i64::from(
            a.read_scalar::<BoolByte>()
                .ctx(path, &format!("read {label}"))?
                .0,
        ),
        Stored::Other => a.read_scalar::<i64>().ctx(path, &format!("read {label}"))?,
    };
    to_bool(v, path, &label)
}

/// Reads a string scalar attribute, checking that it is UTF-8.
pub(crate) fn attr_str(loc: &Location, name: &str, path: &Path, object: &str) -> Result<String> {
    let (a, label) = scalar_attr(loc, name, path, object)?;
    check_type(&a, Want::Text, path, &label)?;
    let v: VarLenUnicode = a.read_scalar().ctx(path, &format!("read {label}"))?;
    utf8(v.as_bytes(), path, &label)
}

/// 0 → false, 1 → true, anything else is [`DatasetError::BadValue`].
fn to_bool(v: i64, path: &Path, object: &str) -> Result<bool> {
    match v {
        0 => Ok(false),
        1 => Ok(true),
        _ => Err(DatasetError::BadValue {
            path: path.to_path_buf(),
            object: object.to_string(),
            value: v.to_string(),
            expected: "0 or 1 (a boolean)".into(),
        }),
    }
}

/// Bytes read from a file as an owned string, if they are UTF-8.
pub(crate) fn utf8(bytes: &[u8], path: &Path, object: &str) -> Result<String> {
    std::str::from_utf8(bytes)
        .map(str::to_owned)
        .map_err(|_| DatasetError::NotUtf8 {
            path: path.to_path_buf(),
            object: object.to_string(),
        })
}

/// A dataset's shape, checked by [`shape`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Shape {
    /// Dimensions (empty for a scalar).
    pub dims: Vec<usize>,
    /// Number of elements, at most [`MAX_ELEMENTS`].
    pub elements: usize,
}

impl Shape {
    /// The dimensions as stored, for error messages.
    pub fn dims_u64(&self) -> Vec<u64> {
        self.dims.iter().map(|&d| d as u64).collect()
    }

    /// The product of the dimensions after the first (1 for a 1-D or scalar
    /// dataset), or `None` if it overflows (possible only with no rows).
    pub fn row_width(&self) -> Option<usize> {
        self.dims
            .get(1..)
            .unwrap_or(&[])
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d))
    }
}

/// Opens dataset `name` of `g` and checks its shape (see [`check`]);
/// `object` is its full name for messages.
pub(crate) fn dataset<'p>(
    g: &hdf5::Group,
    name: &str,
    path: &'p Path,
    object: &str,
) -> Result<Checked<'p>> {
    if !g.link_exists(name) {
        return Err(DatasetError::Missing {
            path: path.to_path_buf(),
            object: object.to_string(),
        });
    }
    let ds = g.dataset(name).ctx(path, &format!("open {object}"))?;
    check(ds, path, object)
}

/// Opens subgroup `name` of `g`; `object` is its full name for messages.
pub(crate) fn group(g: &hdf5::Group, name: &str, path: &Path, object: &str) -> Result<hdf5::Group> {
    if !g.link_exists(name) {
        return Err(DatasetError::Missing {
            path: path.to_path_buf(),
            object: object.to_string(),
        });
    }
    g.group(name).ctx(path, &format!("open {object}"))
}

/// A dataset whose declared shape passed [`check`]; data is read only through it.
pub(crate) struct Checked<'p> {
    ds: hdf5::Dataset,
    path: &'p Path,
    object: String,
    /// The checked shape.
    pub shape: Shape,
}

/// Checks a dataset's declared shape before anything is read: the element
/// count (checked multiplication) is at most [`MAX_ELEMENTS`], the bytes it
/// implies fit in what the file stores for the dataset (times
/// [`MAX_COMPRESSION`] for chunked data), and the data lies in this file.
/// `object` names it in messages.
pub(crate) fn check<'p>(ds: hdf5::Dataset, path: &'p Path, object: &str) -> Result<Checked<'p>> {
    let space = ds
        .space()
        .ctx(path, &format!("read the shape of {object}"))?;
    let dims: Vec<usize> = if space.is_simple() {
        space.shape()
    } else {
        Vec::new()
    };
    let bad = |problem: String| DatasetError::BadShape {
        path: path.to_path_buf(),
        object: object.to_string(),
        shape: dims.iter().map(|&d| d as u64).collect(),
        problem,
    };
    let elements = if space.is_null() {
        0
    } else {
        dims.iter()
            .try_fold(1u64, |n, &d| n.checked_mul(d as u64))
            .ok_or_else(|| bad("has more elements than 64 bits can count".into()))?
    };
    if elements > MAX_ELEMENTS {
        return Err(bad(format!(
            "declares {elements} elements, more than the {MAX_ELEMENTS} (2^31) this reader accepts"
        )));
    }
    let layout = ds.layout();
    if !matches!(
        layout,
        Layout::Compact | Layout::Contiguous | Layout::Chunked
    ) {
        return Err(DatasetError::Unsupported {
            path: path.to_path_buf(),
            object: object.to_string(),
            what: "a virtual dataset (data drawn from other files)",
        });
    }
    let elem = ds
        .dtype()
        .ctx(path, &format!("read the type of {object}"))?
        .size() as u64;
    let bytes = elements
        .checked_mul(elem)
        .ok_or_else(|| bad("has more bytes than 64 bits can count".into()))?;
    let stored = ds.storage_size();
    let chunked = layout == Layout::Chunked;
    let limit = if chunked {
        stored.saturating_mul(MAX_COMPRESSION)
    } else {
        stored
    };
    if bytes > limit {
        return Err(bad(format!(
            "needs {bytes} bytes but the file stores {stored} for it{}",
            if chunked {
                " (at most 1032:1 compressed)"
            } else {
                ""
            }
        )));
    }
    if layout == Layout::Contiguous && bytes > 0 && ds.offset().is_none() {
        return Err(DatasetError::Unsupported {
            path: path.to_path_buf(),
            object: object.to_string(),
            what: "raw data outside this file (external storage)",
        });
    }
    Ok(Checked {
        ds,
        path,
        object: object.to_string(),
        shape: Shape {
            dims,
            // At most MAX_ELEMENTS, which fits usize on every supported target.
            elements: elements as usize,
        },
    })
}

impl Checked<'_> {
    /// The dataset's name in messages.
    pub fn object(&self) -> &str {
        &self.object
    }

    /// Rows (the first dimension; 0 for a scalar).
    pub fn rows(&self) -> u64 {
        self.shape.dims.first().copied().unwrap_or(0) as u64
    }

    /// A [`DatasetError::BadShape`] for this dataset.
    pub fn bad_shape(&self, problem: impl Into<String>) -> DatasetError {
        DatasetError::BadShape {
            path: self.path.to_path_buf(),
            object: self.object.clone(),
            shape: self.shape.dims_u64(),
            problem: problem.into(),
        }
    }

    /// Reads all elements as `T` (which may differ from the stored type).
    fn read<T: H5Type>(&self) -> Result<Vec<T>> {
        let v: Vec<T> = self
            .ds
            .read_raw()
            .ctx(self.path, &format!("read {}", self.object))?;
        if v.len() != self.shape.elements {
            return Err(self.bad_shape(format!("gave {} elements", v.len())));
        }
        Ok(v)
    }

    /// Reads a numeric dataset (HDF5 converts between number types).
    pub fn numbers<T: H5Type>(&self) -> Result<Vec<T>> {
        check_type(&self.ds, Want::Number, self.path, &self.object)?;
        self.read()
    }

    /// Reads a boolean dataset (bytes 0 or 1); `label(i)` names element `i`
    /// in messages.
    pub fn flags(&self, label: impl Fn(usize) -> String) -> Result<Vec<bool>> {
        let raw: Vec<i64> = match check_type(&self.ds, Want::Flag, self.path, &self.object)? {
            Stored::BoolEnum => self
                .read::<BoolByte>()?
                .into_iter()
                .map(|b| i64::from(b.0))
                .collect(),
            Stored::Other => self.read::<i64>()?,
        };
        raw.into_iter()
            .enumerate()
            .map(|(i, v)| to_bool(v, self.path, &label(i)))
            .collect()
    }

    /// Reads a string dataset as `S` (a variable- or fixed-length string
    /// type whose bytes `bytes` gives), checking that every element is UTF-8;
    /// `label(i)` names element `i` in messages.
    pub fn strings<S: H5Type>(
        &self,
        bytes: impl Fn(&S) -> &[u8],
        label: impl Fn(usize) -> String,
    ) -> Result<Vec<String>> {
        check_type(&self.ds, Want::Text, self.path, &self.object)?;
        self.read::<S>()?
            .iter()
            .enumerate()
            .map(|(i, x)| utf8(bytes(x), self.path, &label(i)))
            .collect()
    }
}

/// The names of the links in group `g` (`object` names it), each checked to
/// be UTF-8 and a hard link (soft and external links are refused).
pub(crate) fn member_names(g: &hdf5::Group, path: &Path, object: &str) -> Result<Vec<String>> {
    let links = g
        .links(Default::default(), Default::default())
        .ctx(path, &format!("list {object}"))?;
    links
        .into_iter()
        .map(|(name, info)| {
            // The `hdf5` crate decodes link names lossily: a replacement
            // character marks bytes that were not UTF-8.
            if name.contains(char::REPLACEMENT_CHARACTER) {
                return Err(DatasetError::NotUtf8 {
                    path: path.to_path_buf(),
                    object: format!("a link name in {object}"),
                });
            }
            if info.link_type != LinkType::Hard {
                return Err(DatasetError::Unsupported {
                    path: path.to_path_buf(),
                    object: format!("{object}/{name}"),
                    what: "a soft or external link",
                });
            }
            Ok(name)
        })
        .collect()
}

/// The names of the datasets directly in group `g`, sorted (see [`member_names`]).
pub(crate) fn dataset_names(g: &hdf5::Group, path: &Path, object: &str) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for name in member_names(g, path, object)? {
        let t = g
            .loc_type_by_name(&name)
            .ctx(path, &format!("inspect {object}/{name}"))?;
        if t == hdf5::LocationType::Dataset {
            out.push(name);
        }
    }
    out.sort();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn booleans_are_bytes_0_or_1() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("b.h5");
        let f = hdf5::File::create(&p).unwrap();
        let g = f.create_group("demo").unwrap();
        for (name, b) in [("f", 0u8), ("t", 1), ("two", 2), ("ff", 255)] {
            g.new_attr::<BoolByte>()
                .create(name)
                .unwrap()
                .write_scalar(&BoolByte(b))
                .unwrap();
        }
        g.new_attr::<i64>()
            .create("int")
            .unwrap()
            .write_scalar(&1i64)
            .unwrap();
        g.new_attr::<f32>()
            .create("float")
            .unwrap()
            .write_scalar(&1f32)
            .unwrap();
        assert!(!attr_bool(&g, "f", &p, "demo").unwrap());
        assert!(attr_bool(&g, "t", &p, "demo").unwrap());
        assert!(attr_bool(&g, "int", &p, "demo").unwrap());
        let e = attr_bool(&g, "two", &p, "demo").unwrap_err();
        assert_eq!(
            e.to_string(),
            format!(
                "{}: demo attribute two holds 2, expected 0 or 1 (a boolean)",
                p.display()
            )
        );
        assert!(matches!(
            attr_bool(&g, "ff", &p, "demo"),
            Err(DatasetError::BadValue { .. })
        ));
        assert!(matches!(
            attr_bool(&g, "float", &p, "demo"),
            Err(DatasetError::WrongType { .. })
        ));
        assert!(matches!(
            attr_bool(&g, "nope", &p, "demo"),
            Err(DatasetError::Missing { .. })
        ));
        // A boolean is not a number, nor a string.
        assert!(matches!(
            attr_num::<u64>(&g, "t", &p, "demo"),
            Err(DatasetError::WrongType { .. })
        ));
        assert!(matches!(
            attr_str(&g, "int", &p, "demo"),
            Err(DatasetError::WrongType { .. })
        ));
    }

    #[test]
    fn shape_checks_multiply_with_care() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.h5");
        let f = hdf5::File::create(&p).unwrap();
        let good = f.new_dataset::<f32>().shape((4, 3)).create("good").unwrap();
        good.write_raw(&[0f32; 12]).unwrap();
        assert_eq!(
            check(good, &p, "good").unwrap().shape,
            Shape {
                dims: vec![4, 3],
                elements: 12
            }
        );
        // No data written: contiguous storage is never allocated.
        let empty = f
            .new_dataset::<f32>()
            .shape((4, 3))
            .create("empty")
            .unwrap();
        assert!(matches!(
            check(empty, &p, "empty").map(|c| c.shape),
            Err(DatasetError::BadShape { .. })
        ));
        // Dimensions whose product overflows 64 bits.
        // (the `hdf5` crate itself would overflow declaring it: resize instead)
        let big = f
            .new_dataset::<u8>()
            .shape(hdf5::SimpleExtents::resizable([1, 1024]))
            .chunk((1, 1024))
            .create("big")
            .unwrap();
        big.resize((1usize << 40, 1usize << 30)).unwrap();
        let e = check(big, &p, "big").err().unwrap();
        assert!(e.to_string().contains("more elements than 64 bits"), "{e}");
        // A zero-row dataset is fine even with wide rows.
        let none = f.new_dataset::<u8>().shape((0, 5)).create("none").unwrap();
        assert_eq!(check(none, &p, "none").unwrap().shape.elements, 0);
    }
}
