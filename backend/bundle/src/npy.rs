//! numpy `.npy` files: little-endian, C-order `float32` (`'<f4'`), `int32` (`'<i4'`) and `uint8`
//! (`'|u1'`) arrays of any rank.
//!
//! The reader accepts format versions 1.0, 2.0 and 3.0 and parses the header dict the way numpy does
//! (`ast.literal_eval`: either quote style, any whitespace, trailing commas, `()` and `(n,)` shapes,
//! Python 2's `3L`). The writer emits exactly what `np.save` emits, byte for byte: version 1.0 (2.0
//! only for a header longer than 65535 bytes), keys in sorted order, 21 spare spaces minus the digits of
//! the first dimension (numpy's room for growing the array in place), then spaces and a final `'\n'` so
//! that the data starts at a multiple of 64 bytes.
//!
//! The byte-level functions ([`parse_header`], [`data_bytes`], [`decode_npy`], [`encode_npy`]) report
//! [`NpyError`]; the file functions ([`read_npy`], [`write_npy`]) wrap it in a
//! [`BundleError`] that names the file. Writes are atomic (temporary file, fsync, rename).

mod literal;

use std::fmt::Write as _;
use std::path::Path;

use literal::{Literal, parse_literal};

use crate::BundleError;
use crate::atomic::{read_file, write_atomically};

/// The six bytes every `.npy` file starts with.
pub const MAGIC: [u8; 6] = *b"\x93NUMPY";
/// numpy pads the header so that the data starts at a multiple of this.
const ARRAY_ALIGN: usize = 64;
/// numpy leaves room for this many digits of the first dimension (`len(str(8 * 2**64 - 1))`).
const GROWTH_AXIS_MAX_DIGITS: usize = 21;
/// The dtypes this reader decodes, for error messages.
const SUPPORTED_DTYPES: &str = "float32 ('<f4'), int32 ('<i4') or uint8 ('|u1')";

/// Why bytes are not a `.npy` array this crate can read or write.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NpyError {
    #[error("not a .npy file: expected the magic string \\x93NUMPY, found \"{found}\"")]
    BadMagic { found: String },
    #[error("file is truncated: {what} needs {needed} bytes, the file has {found}")]
    Truncated {
        what: &'static str,
        needed: usize,
        found: usize,
    },
    #[error(".npy format version {major}.{minor} is not supported (this reader supports 1.0, 2.0 and 3.0)")]
    UnsupportedVersion { major: u8, minor: u8 },
    #[error("header of a version 3.0 file is not valid UTF-8")]
    HeaderEncoding,
    #[error("header is not a Python literal: {reason} at character {position} of {header:?}")]
    HeaderSyntax {
        position: usize,
        reason: String,
        header: String,
    },
    #[error("header must be a dict, found {found}")]
    HeaderNotDict { found: String },
    #[error("header must hold exactly the keys 'descr', 'fortran_order' and 'shape', found [{found}]")]
    HeaderKeys { found: String },
    #[error(
        "header field 'descr' must be a dtype string, found {found} (structured dtypes are not supported)"
    )]
    BadDescr { found: String },
    #[error("header field 'fortran_order' must be True or False, found {found}")]
    BadFortranOrder { found: String },
    #[error("header field 'shape' must be a tuple of non-negative integers, found {found}")]
    BadShape { found: String },
    #[error("dtype {found} is not supported; expected {expected} (little-endian)")]
    Dtype { found: String, expected: String },
    #[error(
        "fortran_order is True: only C-order arrays are supported (save np.ascontiguousarray(a) instead)"
    )]
    FortranOrder,
    #[error("shape {shape} has more elements than this machine can address")]
    ShapeOverflow { shape: String },
    #[error("data is {found} bytes, but shape {shape} of {dtype} needs exactly {expected} bytes")]
    DataLength {
        shape: String,
        dtype: &'static str,
        expected: usize,
        found: usize,
    },
    #[error("shape {shape} holds {expected} elements, but {found} values were given")]
    ElementCount {
        shape: String,
        expected: usize,
        found: usize,
    },
    #[error("header of {length} bytes is too long even for .npy version 2.0")]
    HeaderTooLong { length: usize },
}

/// The `.npy` format version of a file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum NpyVersion {
    /// 2-byte header length, latin-1 header. What numpy writes unless the header is huge.
    V1_0,
    /// 4-byte header length, latin-1 header.
    V2_0,
    /// 4-byte header length, UTF-8 header.
    V3_0,
}

impl NpyVersion {
    /// `(major, minor)` as stored in bytes 6 and 7.
    pub const fn major_minor(self) -> (u8, u8) {
        match self {
            NpyVersion::V1_0 => (1, 0),
            NpyVersion::V2_0 => (2, 0),
            NpyVersion::V3_0 => (3, 0),
        }
    }

    const fn length_field_bytes(self) -> usize {
        match self {
            NpyVersion::V1_0 => 2,
            NpyVersion::V2_0 | NpyVersion::V3_0 => 4,
        }
    }
}

/// An element type this crate reads and writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ElementType {
    Float32,
    Int32,
    UInt8,
}

impl ElementType {
    /// The numpy `descr` this crate writes for the type.
    pub const fn descr(self) -> &'static str {
        match self {
            ElementType::Float32 => "<f4",
            ElementType::Int32 => "<i4",
            ElementType::UInt8 => "|u1",
        }
    }

    /// numpy's name of the type (`np.dtype(...).name`).
    pub const fn name(self) -> &'static str {
        match self {
            ElementType::Float32 => "float32",
            ElementType::Int32 => "int32",
            ElementType::UInt8 => "uint8",
        }
    }

    pub const fn size_bytes(self) -> usize {
        match self {
            ElementType::Float32 | ElementType::Int32 => 4,
            ElementType::UInt8 => 1,
        }
    }

    /// The type a `descr` string stands for, if this crate supports it. Byte order is irrelevant for a
    /// single byte, so every spelling of `u1` is accepted.
    pub fn from_descr(descr: &str) -> Option<Self> {
        match descr {
            "<f4" => Some(ElementType::Float32),
            "<i4" => Some(ElementType::Int32),
            "|u1" | "<u1" | ">u1" | "=u1" => Some(ElementType::UInt8),
            _ => None,
        }
    }

    /// `float32 ('<f4')`: the form used in "expected ..." messages.
    fn label(self) -> String {
        format!("{} ('{}')", self.name(), self.descr())
    }
}

/// A parsed `.npy` header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NpyHeader {
    pub version: NpyVersion,
    /// The dtype string as stored, e.g. `<f4`; see [`NpyHeader::element_type`].
    pub descr: String,
    pub fortran_order: bool,
    pub shape: Vec<usize>,
    /// Offset of the first data byte from the start of the file.
    pub data_offset: usize,
}

impl NpyHeader {
    /// The element type, when it is one this crate supports.
    pub fn element_type(&self) -> Option<ElementType> {
        ElementType::from_descr(&self.descr)
    }

    /// Product of the shape (1 for a 0-d array), or `None` on overflow.
    pub fn element_count(&self) -> Option<usize> {
        element_count(&self.shape)
    }

    /// `int32 (240, 320)`: dtype and shape, the way error messages show what a file holds.
    pub fn describe(&self) -> String {
        format!("{} {}", describe_dtype(&self.descr), format_shape(&self.shape))
    }
}

/// Product of a shape (1 for `()`), or `None` on overflow.
pub fn element_count(shape: &[usize]) -> Option<usize> {
    shape
        .iter()
        .try_fold(1usize, |count, &dim| count.checked_mul(dim))
}

/// A shape written the way Python writes a tuple: `()`, `(5,)`, `(2, 3)`.
pub fn format_shape(shape: &[usize]) -> String {
    let mut out = String::from("(");
    for (i, dim) in shape.iter().enumerate() {
        if i > 0 {
            out.push_str(", ");
        }
        let _ = write!(out, "{dim}");
    }
    if shape.len() == 1 {
        out.push(',');
    }
    out.push(')');
    out
}

/// A readable name for any numpy `descr`: `float32` for the supported types, `int64` or
/// `big-endian float32 ('>f4')` for others numpy might write, the quoted string otherwise.
pub fn describe_dtype(descr: &str) -> String {
    if let Some(element) = ElementType::from_descr(descr) {
        return element.name().to_string();
    }
    let mut chars = descr.chars();
    let order = chars.next();
    let kind = chars.next();
    let size: Option<u32> = chars.as_str().parse().ok();
    let base = match (kind, size) {
        (Some('b'), Some(1)) => Some("bool".to_string()),
        (Some('f'), Some(n)) => n.checked_mul(8).map(|bits| format!("float{bits}")),
        (Some('i'), Some(n)) => n.checked_mul(8).map(|bits| format!("int{bits}")),
        (Some('u'), Some(n)) => n.checked_mul(8).map(|bits| format!("uint{bits}")),
        (Some('c'), Some(n)) => n.checked_mul(8).map(|bits| format!("complex{bits}")),
        _ => None,
    };
    match (order, base) {
        (Some('<' | '|'), Some(base)) => base,
        (Some('>'), Some(base)) if size != Some(1) => format!("big-endian {base} ('{descr}')"),
        (Some('>' | '='), Some(base)) => format!("{base} ('{descr}')"),
        _ => format!("'{descr}'"),
    }
}

/// `int64 ('<i8')`, `big-endian float32 ('>f4')`: the form used in "found ..." dtype messages.
fn describe_dtype_with_descr(descr: &str) -> String {
    let described = describe_dtype(descr);
    if described.contains('\'') {
        described
    } else {
        format!("{described} ('{descr}')")
    }
}

/// Error messages quote at most this much of a broken header.
const QUOTED_HEADER_CHARS: usize = 200;

fn abbreviate(text: &str) -> String {
    let mut chars = text.chars();
    let mut out: String = chars.by_ref().take(QUOTED_HEADER_CHARS).collect();
    if chars.next().is_some() {
        out.push_str("...");
    }
    out
}

/// Reads the magic string, version and header dict of a `.npy` file (the whole file or at least its
/// header). Checks the header's syntax and keys, not whether the dtype is supported or the data
/// complete: see [`data_bytes`].
pub fn parse_header(file: &[u8]) -> Result<NpyHeader, NpyError> {
    let truncated = |what, needed| NpyError::Truncated {
        what,
        needed,
        found: file.len(),
    };
    let magic = file
        .get(..MAGIC.len())
        .ok_or(truncated("the magic string", MAGIC.len()))?;
    if magic != MAGIC {
        return Err(NpyError::BadMagic {
            found: magic.escape_ascii().to_string(),
        });
    }
    let (Some(&major), Some(&minor)) = (file.get(6), file.get(7)) else {
        return Err(truncated("the format version", 8));
    };
    let version = match (major, minor) {
        (1, 0) => NpyVersion::V1_0,
        (2, 0) => NpyVersion::V2_0,
        (3, 0) => NpyVersion::V3_0,
        _ => return Err(NpyError::UnsupportedVersion { major, minor }),
    };
    let header_start = 8 + version.length_field_bytes();
    let length_field = file
        .get(8..header_start)
        .ok_or(truncated("the header length", header_start))?;
    let header_length = match *length_field {
        [a, b] => usize::from(u16::from_le_bytes([a, b])),
        [a, b, c, d] => usize::try_from(u32::from_le_bytes([a, b, c, d])).unwrap_or(usize::MAX),
        _ => return Err(truncated("the header length", header_start)),
    };
    let data_offset = header_start.saturating_add(header_length);
    let header_bytes = file
        .get(header_start..data_offset)
        .ok_or(truncated("the header", data_offset))?;
    let text: String = match version {
        NpyVersion::V3_0 => std::str::from_utf8(header_bytes)
            .map_err(|_| NpyError::HeaderEncoding)?
            .into(),
        NpyVersion::V1_0 | NpyVersion::V2_0 => header_bytes.iter().copied().map(char::from).collect(),
    };
    let literal = parse_literal(&text).map_err(|error| NpyError::HeaderSyntax {
        position: error.position,
        reason: error.reason,
        header: abbreviate(&text),
    })?;
    let Literal::Dict(entries) = literal else {
        return Err(NpyError::HeaderNotDict {
            found: abbreviate(&literal.to_string()),
        });
    };

    let keys_error = || NpyError::HeaderKeys {
        found: abbreviate(
            &entries
                .iter()
                .map(|(key, _)| key.to_string())
                .collect::<Vec<_>>()
                .join(", "),
        ),
    };
    let (mut descr, mut fortran_order, mut shape) = (None, None, None);
    for (key, value) in &entries {
        let slot = match key {
            Literal::Str(name) if name == "descr" => &mut descr,
            Literal::Str(name) if name == "fortran_order" => &mut fortran_order,
            Literal::Str(name) if name == "shape" => &mut shape,
            _ => return Err(keys_error()),
        };
        if slot.replace(value).is_some() {
            return Err(keys_error());
        }
    }
    let (Some(descr), Some(fortran_order), Some(shape)) = (descr, fortran_order, shape) else {
        return Err(keys_error());
    };

    let Literal::Str(descr) = descr else {
        return Err(NpyError::BadDescr {
            found: abbreviate(&descr.to_string()),
        });
    };
    let Literal::Bool(fortran_order) = *fortran_order else {
        return Err(NpyError::BadFortranOrder {
            found: abbreviate(&fortran_order.to_string()),
        });
    };
    let bad_shape = || NpyError::BadShape {
        found: abbreviate(&shape.to_string()),
    };
    let Literal::Tuple(dims) = shape else {
        return Err(bad_shape());
    };
    let shape = dims
        .iter()
        .map(|dim| match dim {
            Literal::Int(n) => usize::try_from(*n).ok(),
            _ => None,
        })
        .collect::<Option<Vec<usize>>>()
        .ok_or_else(bad_shape)?;

    Ok(NpyHeader {
        version,
        descr: descr.clone(),
        fortran_order,
        shape,
        data_offset,
    })
}

/// The data bytes of a parsed file, after checking that the array is C-order, of a supported dtype,
/// and exactly as long as its shape says.
pub fn data_bytes<'a>(header: &NpyHeader, file: &'a [u8]) -> Result<&'a [u8], NpyError> {
    let Some(element) = header.element_type() else {
        return Err(NpyError::Dtype {
            found: describe_dtype_with_descr(&header.descr),
            expected: SUPPORTED_DTYPES.into(),
        });
    };
    if header.fortran_order {
        return Err(NpyError::FortranOrder);
    }
    let expected = header
        .element_count()
        .and_then(|count| count.checked_mul(element.size_bytes()))
        .ok_or_else(|| NpyError::ShapeOverflow {
            shape: format_shape(&header.shape),
        })?;
    let data = file.get(header.data_offset..).unwrap_or_default();
    if data.len() != expected {
        return Err(NpyError::DataLength {
            shape: format_shape(&header.shape),
            dtype: element.name(),
            expected,
            found: data.len(),
        });
    }
    Ok(data)
}

mod sealed {
    pub trait Sealed {}
    impl Sealed for f32 {}
    impl Sealed for i32 {}
    impl Sealed for u8 {}
}

/// A Rust type stored as one of the supported numpy dtypes: `f32`, `i32` or `u8`.
pub trait NpyElement: Copy + sealed::Sealed {
    const ELEMENT_TYPE: ElementType;

    /// Decodes little-endian data; a trailing partial element is ignored (callers check the length).
    fn decode_le(data: &[u8]) -> Vec<Self>;

    /// Appends the values' little-endian bytes.
    fn encode_le(values: &[Self], out: &mut Vec<u8>);
}

impl NpyElement for f32 {
    const ELEMENT_TYPE: ElementType = ElementType::Float32;

    fn decode_le(data: &[u8]) -> Vec<Self> {
        data.as_chunks::<4>()
            .0
            .iter()
            .map(|bytes| f32::from_le_bytes(*bytes))
            .collect()
    }

    fn encode_le(values: &[Self], out: &mut Vec<u8>) {
        out.extend(values.iter().flat_map(|v| v.to_le_bytes()));
    }
}

impl NpyElement for i32 {
    const ELEMENT_TYPE: ElementType = ElementType::Int32;

    fn decode_le(data: &[u8]) -> Vec<Self> {
        data.as_chunks::<4>()
            .0
            .iter()
            .map(|bytes| i32::from_le_bytes(*bytes))
            .collect()
    }

    fn encode_le(values: &[Self], out: &mut Vec<u8>) {
        out.extend(values.iter().flat_map(|v| v.to_le_bytes()));
    }
}

impl NpyElement for u8 {
    const ELEMENT_TYPE: ElementType = ElementType::UInt8;

    fn decode_le(data: &[u8]) -> Vec<Self> {
        data.to_vec()
    }

    fn encode_le(values: &[Self], out: &mut Vec<u8>) {
        out.extend_from_slice(values);
    }
}

/// A decoded array: its shape and its elements in C (row-major) order.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray<T> {
    pub shape: Vec<usize>,
    pub data: Vec<T>,
}

/// Decodes a whole `.npy` file whose dtype must be `T`'s.
pub fn decode_npy<T: NpyElement>(file: &[u8]) -> Result<NpyArray<T>, NpyError> {
    let header = parse_header(file)?;
    if header.element_type() != Some(T::ELEMENT_TYPE) {
        return Err(NpyError::Dtype {
            found: describe_dtype_with_descr(&header.descr),
            expected: T::ELEMENT_TYPE.label(),
        });
    }
    let data = data_bytes(&header, file)?;
    Ok(NpyArray {
        data: T::decode_le(data),
        shape: header.shape,
    })
}

/// The header `np.save` writes for a C-order array of this type and shape, padding included.
pub fn encode_header(element: ElementType, shape: &[usize]) -> Result<Vec<u8>, NpyError> {
    let mut dict = format!(
        "{{'descr': '{}', 'fortran_order': False, 'shape': {}, }}",
        element.descr(),
        format_shape(shape)
    );
    if let Some(first) = shape.first() {
        let growth = GROWTH_AXIS_MAX_DIGITS.saturating_sub(first.to_string().len());
        dict.extend(std::iter::repeat_n(' ', growth));
    }
    // The header text plus its final '\n', padded with spaces before that '\n' so that the prefix
    // (magic, version, length) and header end on a multiple of 64. numpy pads by 1 to 64 bytes, never 0.
    let text_length = dict.len() + 1;
    let padded_length =
        |prefix_length: usize| text_length + ARRAY_ALIGN - (prefix_length + text_length) % ARRAY_ALIGN;
    let (version, header_length) = if let Ok(length) = u16::try_from(padded_length(10)) {
        (NpyVersion::V1_0, usize::from(length))
    } else if u32::try_from(padded_length(12)).is_ok() {
        (NpyVersion::V2_0, padded_length(12))
    } else {
        return Err(NpyError::HeaderTooLong { length: text_length });
    };
    let (major, minor) = version.major_minor();
    let mut out = Vec::with_capacity(12 + header_length);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&[major, minor]);
    match u16::try_from(header_length) {
        Ok(length) if version == NpyVersion::V1_0 => out.extend_from_slice(&length.to_le_bytes()),
        _ => {
            let length =
                u32::try_from(header_length).map_err(|_| NpyError::HeaderTooLong { length: text_length })?;
            out.extend_from_slice(&length.to_le_bytes());
        }
    }
    let prefix_length = out.len();
    out.extend_from_slice(dict.as_bytes());
    out.resize(prefix_length + header_length - 1, b' ');
    out.push(b'\n');
    Ok(out)
}

/// Encodes a C-order array as `np.save` would; `data.len()` must equal the product of `shape`.
pub fn encode_npy<T: NpyElement>(shape: &[usize], data: &[T]) -> Result<Vec<u8>, NpyError> {
    let expected = element_count(shape).ok_or_else(|| NpyError::ShapeOverflow {
        shape: format_shape(shape),
    })?;
    if data.len() != expected {
        return Err(NpyError::ElementCount {
            shape: format_shape(shape),
            expected,
            found: data.len(),
        });
    }
    let mut out = encode_header(T::ELEMENT_TYPE, shape)?;
    out.reserve_exact(data.len() * T::ELEMENT_TYPE.size_bytes());
    T::encode_le(data, &mut out);
    Ok(out)
}

/// Reads a `.npy` file of `T`'s dtype (one read of the whole file).
pub fn read_npy<T: NpyElement>(path: &Path) -> Result<NpyArray<T>, BundleError> {
    let file = read_file(path)?;
    decode_npy(&file).map_err(|source| BundleError::Npy {
        path: path.to_path_buf(),
        source,
    })
}

/// Writes a C-order array atomically, byte-identical to `np.save`.
pub fn write_npy<T: NpyElement>(path: &Path, shape: &[usize], data: &[T]) -> Result<(), BundleError> {
    let bytes = encode_npy(shape, data).map_err(|source| BundleError::Npy {
        path: path.to_path_buf(),
        source,
    })?;
    write_atomically(path, &bytes)
}

/// [`write_npy`] for `float32` data.
pub fn write_npy_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), BundleError> {
    write_npy(path, shape, data)
}

/// [`write_npy`] for `int32` data.
pub fn write_npy_i32(path: &Path, shape: &[usize], data: &[i32]) -> Result<(), BundleError> {
    write_npy(path, shape, data)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The header numpy writes for a C-order `(2, 3)` float32 array, worked out by hand:
    /// 10 prefix bytes (`\x93NUMPY`, version `\x01\x00`, header length 118 = `0x76` as u16 LE),
    /// the 59-character dict `{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }`,
    /// 20 growth spaces (21 minus the one digit of `2`), 38 padding spaces and `'\n'`:
    /// 10 + 59 + 20 + 38 + 1 = 128, the next multiple of 64 after the 90 bytes without padding.
    fn numpy_header_f32_2x3() -> Vec<u8> {
        let dict = "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }";
        assert_eq!(dict.len(), 59);
        let mut expected = b"\x93NUMPY\x01\x00\x76\x00".to_vec();
        expected.extend_from_slice(dict.as_bytes());
        expected.extend_from_slice(&[b' '; 20 + 38]);
        expected.push(b'\n');
        assert_eq!(expected.len(), 128);
        expected
    }

    #[test]
    fn golden_bytes_of_np_save_f32_2x3() {
        let values = [1.0f32, -2.5, 0.0, f32::INFINITY, 3.25, -0.0];
        let mut expected = numpy_header_f32_2x3();
        for v in values {
            expected.extend_from_slice(&v.to_le_bytes());
        }
        assert_eq!(encode_npy(&[2, 3], &values), Ok(expected.clone()));
        let decoded = decode_npy::<f32>(&expected);
        assert_eq!(decoded.as_ref().map(|a| a.shape.clone()), Ok(vec![2, 3]));
        let bits: Vec<u32> = decoded
            .map(|a| a.data)
            .unwrap()
            .iter()
            .map(|v| v.to_bits())
            .collect();
        assert_eq!(bits, values.map(f32::to_bits));
    }

    #[test]
    fn header_lengths_match_numpy() {
        // `len(np.lib.format ... header)` as np.save writes them (checked against numpy 2.4).
        let cases: [(ElementType, &[usize], usize); 6] = [
            (ElementType::Float32, &[], 128),
            (ElementType::Int32, &[5], 128),
            (ElementType::Float32, &[240, 320, 3], 128),
            (ElementType::Int32, &[0, 4], 128),
            (ElementType::UInt8, &[1, 2, 3, 4, 5, 6, 7, 8, 9, 10], 128),
            (ElementType::Float32, &[1; 40], 256),
        ];
        for (element, shape, length) in cases {
            let header = encode_header(element, shape).unwrap();
            assert_eq!(header.len(), length, "{shape:?}");
            assert_eq!(header.last(), Some(&b'\n'));
            let parsed = parse_header(&header);
            assert_eq!(parsed.as_ref().map(|h| h.shape.as_slice()), Ok(shape));
            assert_eq!(parsed.map(|h| h.data_offset), Ok(length));
        }
    }

    #[test]
    fn header_of_0d_array_has_no_growth_spaces() {
        let header = encode_header(ElementType::Float32, &[]).unwrap();
        let text = String::from_utf8_lossy(&header[10..]).into_owned();
        assert!(text.starts_with("{'descr': '<f4', 'fortran_order': False, 'shape': (), }"));
        // 10 + 55 + 1 = 66 bytes, padded to 128 with 62 spaces.
        assert_eq!(text.trim_end().len(), 55);
        assert_eq!(header.len(), 128);
    }

    #[test]
    fn padding_is_a_full_block_when_already_aligned() {
        // numpy pads by 64 - (n % 64), never by 0: this shape's header is exactly 128 bytes before
        // padding (10 + 97-character dict + 20 growth spaces + '\n'), and numpy writes 192 bytes.
        let mut shape = vec![1usize; 10];
        shape.push(100_000_000_000);
        let header = encode_header(ElementType::UInt8, &shape).unwrap();
        assert_eq!(header.len(), 192);
        // 20 growth spaces, 64 padding spaces, '\n'.
        assert!(header.ends_with(b" \n") && header[..header.len() - 1].ends_with(&[b' '; 84]));
    }

    fn file_with_header(version: (u8, u8), text: &str, data: &[u8]) -> Vec<u8> {
        let mut out = MAGIC.to_vec();
        out.extend_from_slice(&[version.0, version.1]);
        if version.0 == 1 {
            out.extend_from_slice(&u16::try_from(text.len()).unwrap().to_le_bytes());
        } else {
            out.extend_from_slice(&u32::try_from(text.len()).unwrap().to_le_bytes());
        }
        out.extend_from_slice(text.as_bytes());
        out.extend_from_slice(data);
        out
    }

    fn header_of(text: &str) -> Result<NpyHeader, NpyError> {
        parse_header(&file_with_header((1, 0), text, &[]))
    }

    #[test]
    fn header_variants_parse() {
        let shape = |text: &str| header_of(text).map(|h| h.shape);
        assert_eq!(
            shape("{'descr': '<f4', 'fortran_order': False, 'shape': (), }"),
            Ok(vec![])
        );
        assert_eq!(
            shape("{'descr': '<f4', 'fortran_order': False, 'shape': (7,), }"),
            Ok(vec![7])
        );
        assert_eq!(
            shape("{'descr':'<f4','fortran_order':False,'shape':(2,3)}"),
            Ok(vec![2, 3])
        );
        assert_eq!(
            shape("{ 'shape' : ( 2 , 3 , ) , 'descr' : '<f4' , 'fortran_order' : False }\n"),
            Ok(vec![2, 3])
        );
        assert_eq!(
            shape("{\"descr\": \"<i4\", \"fortran_order\": False, \"shape\": (4, 4)}"),
            Ok(vec![4, 4])
        );
        assert_eq!(
            shape("{'descr': '<f4', 'fortran_order': False, 'shape': (3L, 4L), }"),
            Ok(vec![3, 4])
        );
        assert_eq!(
            shape("{'descr': '<f4', 'fortran_order': False, 'shape': (0, 4), }"),
            Ok(vec![0, 4])
        );
        let header = header_of("{'descr': '|u1', 'fortran_order': True, 'shape': (2,), }");
        assert_eq!(header.as_ref().map(|h| h.fortran_order), Ok(true));
        assert_eq!(header.map(|h| h.element_type()), Ok(Some(ElementType::UInt8)));
    }

    #[test]
    fn header_versions_2_and_3() {
        let text = "{'descr': '<i4', 'fortran_order': False, 'shape': (1,), }\n";
        for (version, expected) in [((2, 0), NpyVersion::V2_0), ((3, 0), NpyVersion::V3_0)] {
            let file = file_with_header(version, text, &7i32.to_le_bytes());
            let header = parse_header(&file);
            assert_eq!(header.as_ref().map(|h| h.version), Ok(expected));
            assert_eq!(header.map(|h| h.data_offset), Ok(12 + text.len()));
            assert_eq!(decode_npy::<i32>(&file).map(|a| a.data), Ok(vec![7]));
        }
    }

    #[test]
    fn refuses_bad_magic() {
        let error = parse_header(b"\x93NUMPX\x01\x00").unwrap_err().to_string();
        assert!(error.contains("magic") && error.contains("NUMPX"), "{error}");
        assert!(matches!(parse_header(b"PK\x03"), Err(NpyError::Truncated { .. })));
    }

    #[test]
    fn refuses_unsupported_version() {
        let file = file_with_header((4, 0), "{}", &[]);
        let error = parse_header(&file).unwrap_err().to_string();
        assert!(error.contains("version 4.0 is not supported"), "{error}");
        assert!(matches!(
            parse_header(&file_with_header((1, 1), "{}", &[])),
            Err(NpyError::UnsupportedVersion { major: 1, minor: 1 })
        ));
    }

    #[test]
    fn refuses_truncated_header() {
        let mut file = file_with_header(
            (1, 0),
            "{'descr': '<f4', 'fortran_order': False, 'shape': (1,), }",
            &[],
        );
        file.truncate(30);
        let error = parse_header(&file).unwrap_err().to_string();
        assert!(
            error.contains("truncated") && error.contains("the header"),
            "{error}"
        );
    }

    #[test]
    fn refuses_wrong_keys_and_values() {
        let message = |text: &str| header_of(text).unwrap_err().to_string();
        assert!(message("{'descr': '<f4', 'shape': (2,)}").contains("exactly the keys"));
        assert!(message("{'descr': '<f4', 'fortran_order': False, 'shape': (2,), 'x': 1}").contains("'x'"));
        assert!(
            message("{'descr': '<f4', 'descr': '<f4', 'fortran_order': False, 'shape': (2,)}")
                .contains("keys")
        );
        assert!(message("{'descr': '<f4', 'fortran_order': 0, 'shape': (2,)}").contains("'fortran_order'"));
        assert!(message("{'descr': '<f4', 'fortran_order': False, 'shape': [2]}").contains("'shape'"));
        assert!(message("{'descr': '<f4', 'fortran_order': False, 'shape': (2)}").contains("found 2"));
        assert!(message("{'descr': '<f4', 'fortran_order': False, 'shape': (-1,)}").contains("non-negative"));
        assert!(
            message("{'descr': [('x', '<f4')], 'fortran_order': False, 'shape': (2,)}")
                .contains("structured")
        );
        assert!(message("['descr']").contains("must be a dict"));
        assert!(message("{'descr': '<f4', 'fortran_order': False, 'shape': (2,) 'x'}").contains("character"));
    }

    #[test]
    fn refuses_big_endian_and_other_dtypes_naming_both() {
        let file = file_with_header(
            (1, 0),
            "{'descr': '>f4', 'fortran_order': False, 'shape': (1,), }",
            &[0; 4],
        );
        let error = decode_npy::<f32>(&file).unwrap_err().to_string();
        assert_eq!(
            error,
            "dtype big-endian float32 ('>f4') is not supported; expected float32 ('<f4') (little-endian)"
        );
        let file = file_with_header(
            (1, 0),
            "{'descr': '<f8', 'fortran_order': False, 'shape': (1,), }",
            &[0; 8],
        );
        let error = decode_npy::<f32>(&file).unwrap_err().to_string();
        assert!(
            error.contains("float64 ('<f8')") && error.contains("expected float32 ('<f4')"),
            "{error}"
        );
        let error = decode_npy::<i32>(&encode_npy(&[1], &[1.0f32]).unwrap())
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("float32 ('<f4')") && error.contains("expected int32 ('<i4')"),
            "{error}"
        );
        let header = header_of("{'descr': '<U3', 'fortran_order': False, 'shape': (1,), }");
        let error = data_bytes(&header.unwrap(), &[]).unwrap_err().to_string();
        assert!(error.contains("'<U3'"), "{error}");
    }

    #[test]
    fn refuses_fortran_order() {
        let file = file_with_header(
            (1, 0),
            "{'descr': '<f4', 'fortran_order': True, 'shape': (2, 2), }",
            &[0; 16],
        );
        assert_eq!(decode_npy::<f32>(&file), Err(NpyError::FortranOrder));
    }

    #[test]
    fn refuses_data_length_other_than_shape_product() {
        let text = "{'descr': '<i4', 'fortran_order': False, 'shape': (2, 3), }";
        for length in [0, 20, 23, 28] {
            let file = file_with_header((1, 0), text, &vec![0; length]);
            let error = decode_npy::<i32>(&file).unwrap_err().to_string();
            assert_eq!(
                error,
                format!("data is {length} bytes, but shape (2, 3) of int32 needs exactly 24 bytes")
            );
        }
        let file = file_with_header((1, 0), text, &[0; 24]);
        assert_eq!(decode_npy::<i32>(&file).map(|a| a.data), Ok(vec![0; 6]));
        let huge = "{'descr': '<i4', 'fortran_order': False, 'shape': (99999999999, 99999999999), }";
        let file = file_with_header((1, 0), huge, &[]);
        assert!(matches!(
            decode_npy::<i32>(&file),
            Err(NpyError::ShapeOverflow { .. })
        ));
    }

    #[test]
    fn encode_refuses_wrong_element_count() {
        let error = encode_npy(&[2, 2], &[1i32, 2, 3]).unwrap_err().to_string();
        assert_eq!(error, "shape (2, 2) holds 4 elements, but 3 values were given");
    }

    #[test]
    fn round_trips_every_type_and_rank() {
        let f = [0.5f32, f32::NAN, -1.0, f32::MIN_POSITIVE, f32::MAX, 7.0];
        let i = [i32::MIN, -1, 0, 1, i32::MAX, 42];
        let u = [0u8, 1, 127, 128, 255, 9];
        for shape in [vec![6], vec![2, 3], vec![3, 2, 1], vec![1, 1, 6, 1]] {
            let decoded = decode_npy::<f32>(&encode_npy(&shape, &f).unwrap());
            let bits = decoded.map(|a| a.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>());
            assert_eq!(bits, Ok(f.map(f32::to_bits).to_vec()));
            assert_eq!(
                decode_npy::<i32>(&encode_npy(&shape, &i).unwrap()).map(|a| a.data),
                Ok(i.to_vec())
            );
            assert_eq!(
                decode_npy::<u8>(&encode_npy(&shape, &u).unwrap()),
                Ok(NpyArray {
                    shape: shape.clone(),
                    data: u.to_vec()
                })
            );
        }
        assert_eq!(
            decode_npy::<f32>(&encode_npy(&[], &[2.0f32]).unwrap()).map(|a| a.data),
            Ok(vec![2.0])
        );
        assert_eq!(
            decode_npy::<i32>(&encode_npy::<i32>(&[0, 4], &[]).unwrap()),
            Ok(NpyArray {
                shape: vec![0, 4],
                data: vec![]
            })
        );
    }

    #[test]
    fn describes_dtypes() {
        assert_eq!(describe_dtype("<f4"), "float32");
        assert_eq!(describe_dtype("<u1"), "uint8");
        assert_eq!(describe_dtype("<i8"), "int64");
        assert_eq!(describe_dtype("|b1"), "bool");
        assert_eq!(describe_dtype(">i4"), "big-endian int32 ('>i4')");
        assert_eq!(describe_dtype("=f8"), "float64 ('=f8')");
        assert_eq!(describe_dtype("|i1"), "int8");
        assert_eq!(describe_dtype("<U5"), "'<U5'");
        assert_eq!(describe_dtype("O"), "'O'");
        assert_eq!(format_shape(&[]), "()");
        assert_eq!(format_shape(&[3]), "(3,)");
        assert_eq!(format_shape(&[240, 320, 3]), "(240, 320, 3)");
    }

    #[test]
    fn write_npy_is_atomic_and_readable() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.npy");
        write_npy_i32(&path, &[2, 2], &[1, 2, 3, 4]).unwrap();
        write_npy_i32(&path, &[1, 1], &[9]).unwrap();
        assert_eq!(
            read_npy::<i32>(&path).unwrap(),
            NpyArray {
                shape: vec![1, 1],
                data: vec![9]
            }
        );
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(
            names,
            vec![std::ffi::OsString::from("a.npy")],
            "no temporary file left behind"
        );
        let error = read_npy::<i32>(&dir.path().join("missing.npy"))
            .unwrap_err()
            .to_string();
        assert!(error.contains("missing.npy"), "{error}");
    }
}
