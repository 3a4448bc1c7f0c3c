//! The batch response codec, the one the replay writes with and the learner's tests and
//! benchmarks encode with: a [`BatchHeader`] at the start of the response slice (encoded
//! little-endian field by field, [`HEADER_BYTES`] reserved), then every array at a
//! 64-byte aligned offset, rows first (`[B, ...]`), so that batch rows can be written by
//! different worker threads into disjoint parts of the slice. The names, dtypes and shapes
//! are those of [`crate::wire::array_names`]. [`BatchView`] reads a response back.

use std::collections::HashMap;

use crate::wire::{
    ARRAY_NAME_LEN, ArrayDesc, BatchHeader, EnvSpec, MAX_ARRAYS, MAX_DIMS, SCHEMA_VERSION,
    array_names, batch_status, dtype, modality_bits,
};

/// Bytes reserved for the encoded header at the start of a response (≥ its 936 bytes).
pub const HEADER_BYTES: usize = 1024;
/// Alignment of every array.
pub const ARRAY_ALIGN: usize = 64;
/// Encoded size of one [`ArrayDesc`].
const DESC_BYTES: usize = ARRAY_NAME_LEN + 4 + 4 + 4 * MAX_DIMS + 8;
/// Encoded size of a [`BatchHeader`].
pub const ENCODED_HEADER_BYTES: usize = 4 * 4 + 8 * 3 + DESC_BYTES * MAX_ARRAYS;
const _: () = assert!(ENCODED_HEADER_BYTES <= HEADER_BYTES);

/// One array of a batch layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ArraySpec {
    /// Its name (an [`array_names`] value).
    pub name: &'static str,
    /// Its [`dtype`].
    pub dtype: u32,
    /// Shape, batch dimension first.
    pub shape: [u32; MAX_DIMS],
    /// Used dimensions.
    pub ndim: usize,
    /// Byte offset in the response.
    pub offset: usize,
    /// Bytes of one batch row.
    pub row_bytes: usize,
}

/// Where every array of one batch lies.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BatchLayout {
    /// The arrays, by increasing offset.
    pub arrays: Vec<ArraySpec>,
    /// Total bytes of the response.
    pub total: usize,
    /// Rows (the batch size).
    pub rows: usize,
}

impl BatchLayout {
    /// The layout of `parts` (name, dtype, shape of one row, and the [`modality_bits`] bit
    /// of the modality it carries, 0 for an array every batch has) for a request asking
    /// for `modalities`.
    fn build(rows: usize, modalities: u32, parts: &[(&'static str, u32, &[u32], u32)]) -> Self {
        let wanted = parts
            .iter()
            .filter(|&&(_, _, _, bit)| bit == 0 || modality_bits::wants(modalities, bit))
            .map(|&(name, kind, inner, _)| {
                let mut shape = vec![rows as u32];
                shape.extend_from_slice(inner);
                (name, kind, shape)
            });
        Self::place(rows, wanted)
    }

    /// The layout of arrays of any shapes (name, dtype, whole shape, batch dimension
    /// first), in order: what the learner's tests and benchmarks encode with.
    pub fn of_arrays<'s>(arrays: impl IntoIterator<Item = (&'static str, u32, &'s [u32])>) -> Self {
        let arrays: Vec<(&'static str, u32, Vec<u32>)> = arrays
            .into_iter()
            .take(MAX_ARRAYS)
            .map(|(name, kind, shape)| (name, kind, shape.to_vec()))
            .collect();
        let rows = arrays
            .first()
            .and_then(|(_, _, shape)| shape.first())
            .map_or(0, |&rows| rows as usize);
        Self::place(rows, arrays.into_iter())
    }

    /// Places each array after the header at the next [`ARRAY_ALIGN`] offset.
    fn place(rows: usize, arrays: impl Iterator<Item = (&'static str, u32, Vec<u32>)>) -> Self {
        let mut offset = HEADER_BYTES;
        let mut placed = Vec::new();
        for (name, kind, whole) in arrays {
            let ndim = whole.len().clamp(1, MAX_DIMS);
            let mut shape = [0u32; MAX_DIMS];
            shape[..ndim].copy_from_slice(&whole[..ndim]);
            let elements: usize = shape[1..ndim].iter().map(|&d| d as usize).product();
            let row_bytes = elements * dtype::size(kind).unwrap_or(1);
            placed.push(ArraySpec {
                name,
                dtype: kind,
                shape,
                ndim,
                offset,
                row_bytes,
            });
            offset = (offset + shape[0] as usize * row_bytes).next_multiple_of(ARRAY_ALIGN);
        }
        BatchLayout {
            arrays: placed,
            total: offset,
            rows,
        }
    }

    /// The layout of a transitions batch with every array (modalities and item info).
    pub fn transitions(spec: &EnvSpec, batch: usize) -> Self {
        Self::transitions_of(spec, batch, modality_bits::EVERYTHING)
    }

    /// The layout of a transitions batch with the arrays `modalities` asks for (a
    /// [`modality_bits`] mask: the modalities' observation arrays, the item info; 0: every
    /// one).
    pub fn transitions_of(spec: &EnvSpec, batch: usize, modalities: u32) -> Self {
        use modality_bits::{IMAGE, ITEM_INFO, PROPRIO, STATE};
        let (c, h, w) = (spec.image_channels, spec.image_height, spec.image_width);
        let stack = spec.frame_stack * c;
        let (p, x, a) = (spec.proprio_size, spec.state_size, spec.action_size);
        Self::build(
            batch,
            modalities,
            &[
                (array_names::OBS, dtype::U8, &[stack, h, w], IMAGE),
                (array_names::PROPRIO, dtype::F32, &[p], PROPRIO),
                (array_names::STATE, dtype::F32, &[x], STATE),
                (array_names::ACTION, dtype::F32, &[a], 0),
                (array_names::REWARD, dtype::F32, &[], 0),
                (array_names::DISCOUNT, dtype::F32, &[], 0),
                (array_names::NEXT_OBS, dtype::U8, &[stack, h, w], IMAGE),
                (array_names::NEXT_PROPRIO, dtype::F32, &[p], PROPRIO),
                (array_names::NEXT_STATE, dtype::F32, &[x], STATE),
                (array_names::KEY, dtype::U64, &[], ITEM_INFO),
                (array_names::PRIORITY_WEIGHT, dtype::F32, &[], ITEM_INFO),
            ],
        )
    }

    /// The layout of a sequences batch with every array (modalities and item info).
    pub fn sequences(spec: &EnvSpec, batch: usize, len: usize) -> Self {
        Self::sequences_of(spec, batch, len, modality_bits::EVERYTHING)
    }

    /// The layout of a sequences batch with the arrays of the modalities in `modalities`.
    pub fn sequences_of(spec: &EnvSpec, batch: usize, len: usize, modalities: u32) -> Self {
        use modality_bits::{IMAGE, ITEM_INFO, PROPRIO, STATE};
        let (c, h, w) = (spec.image_channels, spec.image_height, spec.image_width);
        let (p, x, a) = (spec.proprio_size, spec.state_size, spec.action_size);
        let l = len as u32;
        Self::build(
            batch,
            modalities,
            &[
                (array_names::FRAMES, dtype::U8, &[l, c, h, w], IMAGE),
                (array_names::PROPRIO, dtype::F32, &[l, p], PROPRIO),
                (array_names::STATE, dtype::F32, &[l, x], STATE),
                (array_names::ACTION, dtype::F32, &[l, a], 0),
                (array_names::REWARD, dtype::F32, &[l], 0),
                (array_names::DISCOUNT, dtype::F32, &[l], 0),
                (array_names::FIRST, dtype::U8, &[l], 0),
                (array_names::TERMINAL, dtype::U8, &[l], 0),
                (array_names::KEY, dtype::U64, &[], ITEM_INFO),
            ],
        )
    }

    /// The array of a name.
    pub fn array(&self, name: &str) -> Option<&ArraySpec> {
        self.arrays.iter().find(|a| a.name == name)
    }

    /// The header describing this layout.
    pub fn header(&self, request_id: u64, layout_hash: u64) -> BatchHeader {
        let mut header = empty_header(batch_status::OK, 0, request_id, layout_hash);
        header.array_count = self.arrays.len() as u32;
        header.total_bytes = self.total as u64;
        for (desc, array) in header.arrays.iter_mut().zip(&self.arrays) {
            desc.name[..array.name.len()].copy_from_slice(array.name.as_bytes());
            desc.dtype = array.dtype;
            desc.ndim = array.ndim as u32;
            desc.shape = array.shape;
            desc.offset = array.offset as u64;
        }
        header
    }
}

/// A header with no arrays (timeouts, rejections).
pub fn empty_header(status: u32, detail: u32, request_id: u64, layout_hash: u64) -> BatchHeader {
    BatchHeader {
        schema_version: SCHEMA_VERSION,
        status,
        array_count: 0,
        detail,
        request_id,
        layout_hash,
        total_bytes: HEADER_BYTES as u64,
        arrays: [ArrayDesc {
            name: [0; ARRAY_NAME_LEN],
            dtype: 0,
            ndim: 0,
            shape: [0; MAX_DIMS],
            offset: 0,
        }; MAX_ARRAYS],
    }
}

/// Writes the header little-endian into the first [`ENCODED_HEADER_BYTES`] of `out`.
pub fn encode_header(header: &BatchHeader, out: &mut [u8]) {
    let mut writer = ByteWriter { out, at: 0 };
    writer.u32(header.schema_version);
    writer.u32(header.status);
    writer.u32(header.array_count);
    writer.u32(header.detail);
    writer.u64(header.request_id);
    writer.u64(header.layout_hash);
    writer.u64(header.total_bytes);
    for desc in &header.arrays {
        writer.bytes(&desc.name);
        writer.u32(desc.dtype);
        writer.u32(desc.ndim);
        for &d in &desc.shape {
            writer.u32(d);
        }
        writer.u64(desc.offset);
    }
}

/// Why a batch response was refused: its status, or a header or descriptor that does not
/// describe the bytes, or an array that is not what the reader needs.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BatchError {
    /// The response is shorter than an encoded header; holds its length in bytes.
    #[error("response of {0} bytes is shorter than the header")]
    Short(usize),
    /// The response speaks another wire schema version.
    #[error("batch schema version {got}, this reader speaks {SCHEMA_VERSION}")]
    Schema {
        /// The response's schema version.
        got: u32,
    },
    /// The replay timed the request out (the rate limiter held it, or too few steps).
    #[error("the replay timed out the request (rate limiter or too few steps)")]
    Timeout,
    /// The replay rejected the request; holds the rejection-reason code.
    #[error("the replay rejected the request (detail code {0})")]
    Rejected(u32),
    /// The replay is shutting down.
    #[error("the replay is shutting down")]
    Shutdown,
    /// The header's status is none this reader knows; holds it.
    #[error("unknown batch status {0}")]
    UnknownStatus(u32),
    /// The batch was laid out for another environment layout than the run's.
    #[error("batch layout hash {got:#018x}, the run's is {expected:#018x}")]
    LayoutHash {
        /// The run's layout hash.
        expected: u64,
        /// The response's layout hash.
        got: u64,
    },
    /// The header claims more arrays than a batch can hold.
    #[error("batch claims {count} arrays, at most {MAX_ARRAYS}")]
    ArrayCount {
        /// The claimed array count.
        count: u32,
    },
    /// The header claims more bytes than the response holds.
    #[error("batch claims {claimed} bytes but the response has {actual}")]
    TotalBytes {
        /// The header's total bytes.
        claimed: u64,
        /// The response's length in bytes.
        actual: usize,
    },
    /// A descriptor's name is empty or not NUL-padded printable ASCII.
    #[error("array {index} has a name that is not NUL-padded ASCII")]
    BadName {
        /// The descriptor's position in the header.
        index: usize,
    },
    /// Two descriptors have the same name.
    #[error("array {name:?} appears twice")]
    Duplicate {
        /// The array's name.
        name: String,
    },
    /// A descriptor's dtype is not a `wire::dtype` value.
    #[error("array {name:?} has unknown dtype {dtype}")]
    UnknownDtype {
        /// The array's name.
        name: String,
        /// The descriptor's dtype.
        dtype: u32,
    },
    /// An array the reader needs has another dtype than it expects.
    #[error("array {name:?} has dtype {got}, expected {expected}")]
    WrongDtype {
        /// The array's name.
        name: String,
        /// The dtype the reader needs.
        expected: u32,
        /// The descriptor's dtype.
        got: u32,
    },
    /// A descriptor has more than [`MAX_DIMS`] dimensions, or non-zero sizes past its
    /// `ndim`.
    #[error("array {name:?} has ndim {ndim} (max {MAX_DIMS}) or non-zero unused dims")]
    BadDims {
        /// The array's name.
        name: String,
        /// The descriptor's dimension count.
        ndim: u32,
    },
    /// An array the reader needs has another shape than it expects.
    #[error("array {name:?} has shape {got:?}, expected {expected:?}")]
    WrongShape {
        /// The array's name.
        name: String,
        /// The shape the reader expects.
        expected: Vec<i64>,
        /// The descriptor's shape.
        got: Vec<i64>,
    },
    /// A descriptor's offset is not a multiple of its element size.
    #[error("array {name:?} at offset {offset} is not aligned to its {align}-byte elements")]
    Misaligned {
        /// The array's name.
        name: String,
        /// The descriptor's byte offset.
        offset: u64,
        /// The element size in bytes.
        align: usize,
    },
    /// A descriptor's byte range runs past the header's total bytes.
    #[error("array {name:?} spans bytes {start}..{end}, past the {total} used bytes")]
    OutOfBounds {
        /// The array's name.
        name: String,
        /// The range's first byte.
        start: u64,
        /// The range's end (exclusive; `u64::MAX` where it overflows).
        end: u64,
        /// The header's total bytes.
        total: u64,
    },
    /// An array the reader needs is not in the batch; holds its name.
    #[error("required array {0:?} is missing")]
    Missing(&'static str),
    /// An f32 array the reader needs holds a NaN or an infinity.
    #[error("array {name:?} holds a non-finite value")]
    NonFinite {
        /// The array's name.
        name: String,
    },
}

/// Decodes a header written by [`encode_header`].
pub fn decode_header(bytes: &[u8]) -> Result<BatchHeader, BatchError> {
    if bytes.len() < ENCODED_HEADER_BYTES {
        return Err(BatchError::Short(bytes.len()));
    }
    let mut reader = ByteReader { bytes, at: 0 };
    let mut header = empty_header(0, 0, 0, 0);
    header.schema_version = reader.u32();
    header.status = reader.u32();
    header.array_count = reader.u32();
    header.detail = reader.u32();
    header.request_id = reader.u64();
    header.layout_hash = reader.u64();
    header.total_bytes = reader.u64();
    for desc in header.arrays.iter_mut() {
        desc.name.copy_from_slice(reader.take(ARRAY_NAME_LEN));
        desc.dtype = reader.u32();
        desc.ndim = reader.u32();
        for d in desc.shape.iter_mut() {
            *d = reader.u32();
        }
        desc.offset = reader.u64();
    }
    Ok(header)
}

fn check_schema(header: &BatchHeader) -> Result<(), BatchError> {
    if header.schema_version == SCHEMA_VERSION {
        Ok(())
    } else {
        Err(BatchError::Schema {
            got: header.schema_version,
        })
    }
}

/// Refuses a header whose status is not OK, or that was laid out for another run
/// (`layout_hash`).
pub fn check_status(header: &BatchHeader, layout_hash: u64) -> Result<(), BatchError> {
    match header.status {
        batch_status::OK => {}
        batch_status::TIMEOUT => return Err(BatchError::Timeout),
        batch_status::REJECTED => return Err(BatchError::Rejected(header.detail)),
        batch_status::SHUTDOWN => return Err(BatchError::Shutdown),
        other => return Err(BatchError::UnknownStatus(other)),
    }
    if header.layout_hash != layout_hash {
        return Err(BatchError::LayoutHash {
            expected: layout_hash,
            got: header.layout_hash,
        });
    }
    Ok(())
}

/// One checked descriptor: where its bytes are and its shape.
#[derive(Debug, Clone)]
struct CheckedArray {
    desc: ArrayDesc,
    shape: Vec<i64>,
    start: usize,
    len: usize,
}

/// A batch response whose header and every descriptor were checked against its bytes
/// (schema, count, names, dtypes, dims, alignment, bounds, duplicates): the one reader of
/// the batch wire format, for transitions and sequences alike, in the learner and in the
/// replay's tests and benchmarks. The bytes come from another process, so nothing is read
/// before its descriptor is checked.
#[derive(Debug)]
pub struct BatchView<'a> {
    /// The header.
    pub header: BatchHeader,
    arrays: HashMap<String, CheckedArray>,
    bytes: &'a [u8],
}

impl<'a> BatchView<'a> {
    /// Decodes the header at the start of `bytes` and checks every descriptor; the status
    /// is left to the caller ([`check_status`]), so a refusal can be read too.
    pub fn parse(bytes: &'a [u8]) -> Result<Self, BatchError> {
        let header = decode_header(bytes)?;
        Self::new(&header, bytes)
    }

    /// Checks a header that came beside the bytes (the service's user header): its status
    /// is OK and its layout hash the run's, then every descriptor against `bytes`.
    pub fn checked(
        header: &BatchHeader,
        bytes: &'a [u8],
        layout_hash: u64,
    ) -> Result<Self, BatchError> {
        check_schema(header)?;
        check_status(header, layout_hash)?;
        Self::new(header, bytes)
    }

    fn new(header: &BatchHeader, bytes: &'a [u8]) -> Result<Self, BatchError> {
        check_schema(header)?;
        if header.array_count as usize > MAX_ARRAYS {
            return Err(BatchError::ArrayCount {
                count: header.array_count,
            });
        }
        if header.total_bytes > bytes.len() as u64 {
            return Err(BatchError::TotalBytes {
                claimed: header.total_bytes,
                actual: bytes.len(),
            });
        }
        let mut arrays = HashMap::new();
        for (index, desc) in header.arrays[..header.array_count as usize]
            .iter()
            .enumerate()
        {
            let name = checked_name(desc, index)?;
            let array = check_desc(desc, &name, header.total_bytes)?;
            if arrays.insert(name.clone(), array).is_some() {
                return Err(BatchError::Duplicate { name });
            }
        }
        Ok(BatchView {
            header: *header,
            arrays,
            bytes,
        })
    }

    /// The bytes of array `name` after checking that its dtype is `dtype` and its shape
    /// `expected`.
    pub fn read(
        &self,
        name: &'static str,
        dtype: u32,
        expected: &[i64],
    ) -> Result<&'a [u8], BatchError> {
        let array = self.arrays.get(name).ok_or(BatchError::Missing(name))?;
        if array.desc.dtype != dtype {
            return Err(BatchError::WrongDtype {
                name: name.into(),
                expected: dtype,
                got: array.desc.dtype,
            });
        }
        if array.shape != expected {
            return Err(BatchError::WrongShape {
                name: name.into(),
                expected: expected.to_vec(),
                got: array.shape.clone(),
            });
        }
        Ok(&self.bytes[array.start..array.start + array.len])
    }

    /// The descriptor and bytes of a named array.
    pub fn array(&self, name: &str) -> Option<(&ArrayDesc, &'a [u8])> {
        let array = self.arrays.get(name)?;
        Some((
            &array.desc,
            &self.bytes[array.start..array.start + array.len],
        ))
    }

    /// A named f32 array, copied out.
    pub fn f32s(&self, name: &str) -> Option<Vec<f32>> {
        let (desc, bytes) = self.array(name)?;
        (desc.dtype == dtype::F32).then(|| {
            bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
        })
    }

    /// A named u64 array, copied out.
    pub fn u64s(&self, name: &str) -> Option<Vec<u64>> {
        let (desc, bytes) = self.array(name)?;
        (desc.dtype == dtype::U64).then(|| {
            bytes
                .chunks_exact(8)
                .map(|c| u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect()
        })
    }

    /// A named u8 array.
    pub fn u8s(&self, name: &str) -> Option<&'a [u8]> {
        let (desc, bytes) = self.array(name)?;
        (desc.dtype == dtype::U8).then_some(bytes)
    }
}

/// A descriptor's name: NUL-padded printable ASCII, not empty.
fn checked_name(desc: &ArrayDesc, index: usize) -> Result<String, BatchError> {
    let end = desc
        .name
        .iter()
        .position(|&b| b == 0)
        .unwrap_or(ARRAY_NAME_LEN);
    let (used, padding) = desc.name.split_at(end);
    if used.is_empty()
        || !used.iter().all(|b| b.is_ascii_graphic())
        || padding.iter().any(|&b| b != 0)
    {
        return Err(BatchError::BadName { index });
    }
    Ok(String::from_utf8_lossy(used).into_owned())
}

/// Checks one descriptor's dtype, dims, alignment and bounds (within `total` bytes).
fn check_desc(desc: &ArrayDesc, name: &str, total: u64) -> Result<CheckedArray, BatchError> {
    let element = dtype::size(desc.dtype).ok_or_else(|| BatchError::UnknownDtype {
        name: name.into(),
        dtype: desc.dtype,
    })?;
    let ndim = desc.ndim as usize;
    if ndim > MAX_DIMS || desc.shape[ndim.min(MAX_DIMS)..].iter().any(|&d| d != 0) {
        return Err(BatchError::BadDims {
            name: name.into(),
            ndim: desc.ndim,
        });
    }
    if !desc.offset.is_multiple_of(element as u64) {
        return Err(BatchError::Misaligned {
            name: name.into(),
            offset: desc.offset,
            align: element,
        });
    }
    let shape: Vec<i64> = desc.shape[..ndim].iter().map(|&d| i64::from(d)).collect();
    let len = shape
        .iter()
        .try_fold(element as u64, |acc, &d| acc.checked_mul(d as u64));
    match len.and_then(|len| Some((len, desc.offset.checked_add(len)?))) {
        Some((len, end)) if end <= total => Ok(CheckedArray {
            desc: *desc,
            shape,
            start: desc.offset as usize,
            len: len as usize,
        }),
        end => Err(BatchError::OutOfBounds {
            name: name.into(),
            start: desc.offset,
            end: end.map_or(u64::MAX, |(_, end)| end),
            total,
        }),
    }
}

struct ByteWriter<'a> {
    out: &'a mut [u8],
    at: usize,
}

impl ByteWriter<'_> {
    fn bytes(&mut self, bytes: &[u8]) {
        self.out[self.at..self.at + bytes.len()].copy_from_slice(bytes);
        self.at += bytes.len();
    }
    fn u32(&mut self, value: u32) {
        self.bytes(&value.to_le_bytes());
    }
    fn u64(&mut self, value: u64) {
        self.bytes(&value.to_le_bytes());
    }
}

struct ByteReader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> ByteReader<'a> {
    fn take(&mut self, len: usize) -> &'a [u8] {
        let out = &self.bytes[self.at..self.at + len];
        self.at += len;
        out
    }
    fn u32(&mut self) -> u32 {
        let b = self.take(4);
        u32::from_le_bytes([b[0], b[1], b[2], b[3]])
    }
    fn u64(&mut self) -> u64 {
        let b = self.take(8);
        u64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::EnvSpecParams;

    fn spec() -> EnvSpec {
        EnvSpec::new(&EnvSpecParams {
            task: "t",
            image: (3, 84, 84),
            proprio_size: 42,
            state_size: 0,
            action_low: &[-1.0; 9],
            action_high: &[1.0; 9],
            frame_stack: 3,
        })
        .unwrap()
    }

    #[test]
    fn header_fits_and_round_trips() {
        let layout = BatchLayout::transitions(&spec(), 256);
        let header = layout.header(42, 7);
        let mut out = vec![0u8; layout.total];
        encode_header(&header, &mut out);
        assert_eq!(decode_header(&out).unwrap(), header);
        let view = BatchView::parse(&out).unwrap();
        let (desc, bytes) = view.array(array_names::OBS).unwrap();
        assert_eq!(&desc.shape[..4], &[256, 9, 84, 84]);
        assert_eq!(bytes.len(), 256 * 9 * 84 * 84);
        assert_eq!(desc.offset % ARRAY_ALIGN as u64, 0);
        assert_eq!(view.f32s(array_names::STATE).unwrap().len(), 0);
        assert!(
            view.f32s(array_names::OBS).is_none(),
            "dtype mismatch gives None"
        );
    }

    #[test]
    fn arrays_do_not_overlap() {
        let layout = BatchLayout::sequences(&spec(), 32, 32);
        for pair in layout.arrays.windows(2) {
            assert!(
                pair[0].offset + 32 * pair[0].row_bytes <= pair[1].offset,
                "{pair:?}"
            );
        }
        assert!(layout.total >= layout.arrays.last().unwrap().offset + 32 * 8);
    }

    #[test]
    fn out_of_range_arrays_are_refused() {
        let layout = BatchLayout::transitions(&spec(), 4);
        let mut header = layout.header(1, 2);
        let mut out = vec![0u8; layout.total];
        header.arrays[0].offset = layout.total as u64;
        encode_header(&header, &mut out);
        assert!(matches!(
            BatchView::parse(&out),
            Err(BatchError::OutOfBounds { .. })
        ));
        assert!(matches!(
            BatchView::parse(&out[..10]),
            Err(BatchError::Short(10))
        ));
    }
}
