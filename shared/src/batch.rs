//! The batch response codec, the one the replay writes with and the learner's tests and
//! benchmarks encode with: a [`BatchHeader`] at the start of the response slice (encoded
//! little-endian field by field, [`HEADER_BYTES`] reserved), then every array at a
//! 64-byte aligned offset, rows first (`[B, ...]`), so that batch rows can be written by
//! different worker threads into disjoint parts of the slice. The names, dtypes and shapes
//! are those of [`crate::wire::array_names`]. [`BatchView`] reads a response back.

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

/// Why a response could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ViewError {
    /// The response is shorter than an encoded header; holds its length in bytes.
    #[error("response of {0} bytes is shorter than the header")]
    Short(usize),
    /// A descriptor's byte range runs past the end of the response.
    #[error("array {name} ({offset} + {bytes} bytes) lies outside the {len}-byte response")]
    OutOfRange {
        /// The array's name.
        name: String,
        /// The descriptor's byte offset.
        offset: u64,
        /// The array's length in bytes.
        bytes: usize,
        /// The response's length in bytes.
        len: usize,
    },
    /// A descriptor has an unknown dtype or more than [`MAX_DIMS`] dimensions.
    #[error("array {name} has unknown dtype {dtype} or {ndim} dims")]
    BadDesc {
        /// The array's name.
        name: String,
        /// The descriptor's dtype.
        dtype: u32,
        /// The descriptor's dimension count.
        ndim: u32,
    },
    /// The header lists more arrays than fit in it; holds the listed count.
    #[error("the header lists {0} arrays, at most {MAX_ARRAYS} fit")]
    TooManyArrays(u32),
}

/// Decodes a header written by [`encode_header`].
pub fn decode_header(bytes: &[u8]) -> Result<BatchHeader, ViewError> {
    if bytes.len() < ENCODED_HEADER_BYTES {
        return Err(ViewError::Short(bytes.len()));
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

/// A decoded response: its header and bounds-checked array access.
#[derive(Debug)]
pub struct BatchView<'a> {
    /// The header.
    pub header: BatchHeader,
    bytes: &'a [u8],
}

impl<'a> BatchView<'a> {
    /// Decodes and checks every array's bounds.
    pub fn parse(bytes: &'a [u8]) -> Result<Self, ViewError> {
        let header = decode_header(bytes)?;
        if header.array_count as usize > MAX_ARRAYS {
            return Err(ViewError::TooManyArrays(header.array_count));
        }
        for desc in &header.arrays[..header.array_count as usize] {
            let name = desc_name(desc).to_string();
            let size = dtype::size(desc.dtype);
            let (Some(size), true) = (size, desc.ndim as usize <= MAX_DIMS) else {
                return Err(ViewError::BadDesc {
                    name,
                    dtype: desc.dtype,
                    ndim: desc.ndim,
                });
            };
            let elements: usize = desc.shape[..desc.ndim as usize]
                .iter()
                .map(|&d| d as usize)
                .product();
            let end = (desc.offset as usize).checked_add(elements * size);
            if end.is_none_or(|end| end > bytes.len()) {
                return Err(ViewError::OutOfRange {
                    name,
                    offset: desc.offset,
                    bytes: elements * size,
                    len: bytes.len(),
                });
            }
        }
        Ok(BatchView { header, bytes })
    }

    /// The descriptor and bytes of a named array.
    pub fn array(&self, name: &str) -> Option<(&ArrayDesc, &'a [u8])> {
        let desc = self.header.arrays[..self.header.array_count as usize]
            .iter()
            .find(|d| desc_name(d) == name)?;
        let elements: usize = desc.shape[..desc.ndim as usize]
            .iter()
            .map(|&d| d as usize)
            .product();
        let size = dtype::size(desc.dtype)?;
        let start = desc.offset as usize;
        Some((desc, &self.bytes[start..start + elements * size]))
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

/// The name of a descriptor, up to its first NUL.
pub fn desc_name(desc: &ArrayDesc) -> &str {
    let end = desc
        .name
        .iter()
        .position(|&b| b == 0)
        .unwrap_or(ARRAY_NAME_LEN);
    std::str::from_utf8(&desc.name[..end]).unwrap_or("")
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
            Err(ViewError::OutOfRange { .. })
        ));
        assert!(matches!(
            BatchView::parse(&out[..10]),
            Err(ViewError::Short(10))
        ));
    }
}
