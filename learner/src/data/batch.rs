//! The learner's [`TransitionBatch`]: n-step transitions as tensors, parsed from a replay
//! batch response (a [`BatchHeader`] and the response bytes) by [`parse_transitions`], a
//! pure function that checks every descriptor (name, dtype, shape, offset, bounds) before
//! touching the bytes, since they come from another process. [`encode_arrays`] writes
//! the same layout with the replay's own codec, `mmrl_shared::batch` (tests, benchmarks,
//! in-process feeding).

use mmrl_shared::batch::{BatchLayout, BatchView, encode_header};
use mmrl_shared::nets::{Modality, ObsDims, ObsTensors};
use mmrl_shared::wire::{BatchHeader, array_names as names, dtype};
use tch::{Device, Kind, Tensor};

/// A batch of n-step transitions `(o_t, a_t, Σγ^i r_{t+i}, γ^n·∏d, o_{t+n})`.
#[derive(Debug)]
pub struct TransitionBatch {
    /// `o_t`.
    pub obs: ObsTensors,
    /// f32 `[B, A]`, `a_t`.
    pub action: Tensor,
    /// f32 `[B]`, the discounted n-step reward sum.
    pub reward: Tensor,
    /// f32 `[B]`, the bootstrap discount (0 after a terminal).
    pub discount: Tensor,
    /// `o_{t+n}`.
    pub next_obs: ObsTensors,
}

impl TransitionBatch {
    /// Items in the batch.
    pub fn len(&self) -> i64 {
        self.action.size()[0]
    }

    /// True for an empty batch.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The batch on `device` (a no-op on the same device; asynchronous from pinned
    /// memory to a CUDA device, see [`to_device_async`]).
    pub fn to_device(&self, device: Device) -> TransitionBatch {
        self.map(|t| to_device_async(t, device))
    }

    /// The batch in page-locked host memory ([`pin`]), for asynchronous copies to CUDA.
    pub fn pinned(&self) -> TransitionBatch {
        self.map(pin)
    }

    fn map(&self, f: impl Fn(&Tensor) -> Tensor) -> TransitionBatch {
        let map_obs = |obs: &ObsTensors| ObsTensors {
            image: obs.image.as_ref().map(&f),
            proprio: obs.proprio.as_ref().map(&f),
            state: obs.state.as_ref().map(&f),
        };
        TransitionBatch {
            obs: map_obs(&self.obs),
            action: f(&self.action),
            reward: f(&self.reward),
            discount: f(&self.discount),
            next_obs: map_obs(&self.next_obs),
        }
    }

    /// The same items, shallow (shares storage).
    pub fn shallow_clone(&self) -> TransitionBatch {
        self.to_device(self.action.device())
    }
}

/// `tensor` on `device`: the same tensor where it is there already; to a CUDA device a
/// non-blocking copy (truly asynchronous from pinned memory, ordered on the device's
/// current stream, so the update that reads it waits for it and the host does not).
pub fn to_device_async(tensor: &Tensor, device: Device) -> Tensor {
    if tensor.device() == device {
        tensor.shallow_clone()
    } else if device.is_cuda() {
        tensor.to_device_(device, tensor.kind(), true, false)
    } else {
        tensor.to_device(device)
    }
}

/// `tensor` copied into page-locked host memory where CUDA is there to pin it; the same
/// tensor otherwise (or if pinning fails).
pub fn pin(tensor: &Tensor) -> Tensor {
    if tensor.device() != Device::Cpu || !tch::Cuda::is_available() {
        return tensor.shallow_clone();
    }
    tensor
        .f_pin_memory(Device::Cuda(0))
        .unwrap_or_else(|_| tensor.shallow_clone())
}

/// What a learner expects of a batch: the sizes and the modalities it will read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BatchSpec {
    /// Items per batch.
    pub batch: usize,
    /// Observation and action sizes.
    pub dims: ObsDims,
    /// Modalities that must be present.
    pub modalities: Vec<Modality>,
    /// The run's `EnvSpec::layout_hash`.
    pub layout_hash: u64,
}

pub use mmrl_shared::batch::BatchError;

/// Copies array `name` of a checked response into a CPU tensor after checking that its
/// dtype is `kind` and its shape `expected`; an f32 array must be finite.
pub(crate) fn take(
    view: &BatchView<'_>,
    name: &'static str,
    kind: u32,
    expected: Vec<i64>,
) -> Result<Tensor, BatchError> {
    let bytes = view.read(name, kind, &expected)?;
    let (tch_kind, check_finite) = match kind {
        dtype::U8 => (Kind::Uint8, false),
        dtype::F32 => (Kind::Float, true),
        _ => (Kind::Int64, false),
    };
    // Copies (from_data_size owns its storage), so the response can be released.
    let tensor = Tensor::from_data_size(bytes, &expected, tch_kind);
    if check_finite && tensor.isfinite().all().int64_value(&[]) == 0 {
        return Err(BatchError::NonFinite { name: name.into() });
    }
    Ok(tensor)
}

/// Parses a transitions batch response into CPU tensors, checking the header and every
/// array descriptor against `spec`. Arrays the learner does not read are still checked
/// for bounds; f32 arrays that are read must be finite.
pub fn parse_transitions(
    header: &BatchHeader,
    bytes: &[u8],
    spec: &BatchSpec,
) -> Result<TransitionBatch, BatchError> {
    let view = BatchView::checked(header, bytes, spec.layout_hash)?;
    let b = spec.batch as i64;
    let take = |name, kind, expected| take(&view, name, kind, expected);
    let uses = |modality| spec.modalities.contains(&modality);
    let obs_pair = |modality, first: &'static str, next: &'static str, kind, dims: Vec<i64>| {
        if !uses(modality) {
            return Ok::<_, BatchError>((None, None));
        }
        let mut full = vec![b];
        full.extend(dims);
        Ok((
            Some(take(first, kind, full.clone())?),
            Some(take(next, kind, full)?),
        ))
    };
    let image_dims = spec.dims.image.map(|(c, h, w)| vec![c, h, w]);
    let (image, next_image) = match image_dims {
        Some(dims) => obs_pair(
            Modality::Image,
            names::OBS,
            names::NEXT_OBS,
            dtype::U8,
            dims,
        )?,
        None if uses(Modality::Image) => return Err(BatchError::Missing(names::OBS)),
        None => (None, None),
    };
    let (proprio, next_proprio) = obs_pair(
        Modality::Proprio,
        names::PROPRIO,
        names::NEXT_PROPRIO,
        dtype::F32,
        vec![spec.dims.proprio],
    )?;
    let (state, next_state) = obs_pair(
        Modality::State,
        names::STATE,
        names::NEXT_STATE,
        dtype::F32,
        vec![spec.dims.state],
    )?;
    let action = take(names::ACTION, dtype::F32, vec![b, spec.dims.action])?;
    let reward = take(names::REWARD, dtype::F32, vec![b])?;
    let discount = take(names::DISCOUNT, dtype::F32, vec![b])?;
    Ok(TransitionBatch {
        obs: ObsTensors {
            image,
            proprio,
            state,
        },
        action,
        reward,
        discount,
        next_obs: ObsTensors {
            image: next_image,
            proprio: next_proprio,
            state: next_state,
        },
    })
}

/// One array to encode: name, dtype and shape, and its bytes (little-endian).
#[derive(Debug, Clone)]
pub struct EncodedArray {
    /// Array name (`obs`, `action`, ...).
    pub name: &'static str,
    /// A `wire::dtype` value.
    pub dtype: u32,
    /// Shape.
    pub shape: Vec<u32>,
    /// Raw bytes.
    pub bytes: Vec<u8>,
}

/// Lays arrays out as the replay does, with its codec ([`mmrl_shared::batch`]): the
/// encoded header at the start, each array at the next 64-byte aligned offset, in order.
/// Panics never; arrays past `wire::MAX_ARRAYS` are dropped (tests pass fewer).
pub fn encode_arrays(arrays: &[EncodedArray], layout_hash: u64) -> (BatchHeader, Vec<u8>) {
    let layout = BatchLayout::of_arrays(
        arrays
            .iter()
            .map(|array| (array.name, array.dtype, array.shape.as_slice())),
    );
    let header = layout.header(0, layout_hash);
    let mut bytes = vec![0u8; layout.total];
    encode_header(&header, &mut bytes);
    for (spec, array) in layout.arrays.iter().zip(arrays) {
        // Each array's bytes in its own slot (a test's mismatched bytes never spill over).
        let len = array
            .bytes
            .len()
            .min(spec.shape[0] as usize * spec.row_bytes);
        bytes[spec.offset..spec.offset + len].copy_from_slice(&array.bytes[..len]);
    }
    (header, bytes)
}

/// The arrays of a batch's tensors, for [`encode_arrays`].
pub fn batch_arrays(batch: &TransitionBatch) -> Vec<EncodedArray> {
    fn array(name: &'static str, tensor: &Tensor) -> EncodedArray {
        let tensor = tensor.to_device(Device::Cpu).contiguous();
        let (dtype, element) = match tensor.kind() {
            Kind::Uint8 => (dtype::U8, 1),
            Kind::Int64 => (dtype::U64, 8),
            _ => (dtype::F32, 4),
        };
        let tensor = if dtype == dtype::F32 {
            tensor.to_kind(Kind::Float)
        } else {
            tensor
        };
        let mut bytes = vec![0u8; tensor.numel() * element];
        tensor.copy_data_u8(&mut bytes, tensor.numel());
        EncodedArray {
            name,
            dtype,
            shape: tensor.size().iter().map(|&d| d as u32).collect(),
            bytes,
        }
    }
    let mut out = Vec::new();
    let mut push = |name, tensor: &Option<Tensor>| {
        if let Some(tensor) = tensor {
            out.push(array(name, tensor));
        }
    };
    push(names::OBS, &batch.obs.image);
    push(names::PROPRIO, &batch.obs.proprio);
    push(names::STATE, &batch.obs.state);
    push(names::NEXT_OBS, &batch.next_obs.image);
    push(names::NEXT_PROPRIO, &batch.next_obs.proprio);
    push(names::NEXT_STATE, &batch.next_obs.state);
    out.push(array(names::ACTION, &batch.action));
    out.push(array(names::REWARD, &batch.reward));
    out.push(array(names::DISCOUNT, &batch.discount));
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use mmrl_shared::wire::{
        ARRAY_NAME_LEN, ArrayDesc, MAX_ARRAYS, MAX_DIMS, SCHEMA_VERSION, batch_status,
    };

    fn spec() -> BatchSpec {
        BatchSpec {
            batch: 4,
            dims: ObsDims {
                image: Some((6, 8, 8)),
                proprio: 3,
                state: 2,
                action: 2,
            },
            modalities: vec![Modality::Image, Modality::Proprio],
            layout_hash: 0xabc,
        }
    }

    fn sample_batch() -> TransitionBatch {
        let options = (Kind::Float, Device::Cpu);
        TransitionBatch {
            obs: ObsTensors {
                image: Some(Tensor::randint(
                    256,
                    [4, 6, 8, 8],
                    (Kind::Uint8, Device::Cpu),
                )),
                proprio: Some(Tensor::randn([4, 3], options)),
                state: None,
            },
            action: Tensor::rand([4, 2], options),
            reward: Tensor::rand([4], options),
            discount: Tensor::from_slice(&[0.99f32, 0.0, 0.97, 0.5]),
            next_obs: ObsTensors {
                image: Some(Tensor::randint(
                    256,
                    [4, 6, 8, 8],
                    (Kind::Uint8, Device::Cpu),
                )),
                proprio: Some(Tensor::randn([4, 3], options)),
                state: None,
            },
        }
    }

    fn encoded() -> (TransitionBatch, BatchHeader, Vec<u8>) {
        let batch = sample_batch();
        let (header, bytes) = encode_arrays(&batch_arrays(&batch), 0xabc);
        (batch, header, bytes)
    }

    #[test]
    fn round_trips_every_array() {
        let (batch, header, bytes) = encoded();
        let parsed = parse_transitions(&header, &bytes, &spec()).unwrap();
        assert!(
            parsed
                .obs
                .image
                .as_ref()
                .unwrap()
                .equal(batch.obs.image.as_ref().unwrap())
        );
        assert!(
            parsed
                .next_obs
                .proprio
                .as_ref()
                .unwrap()
                .equal(batch.next_obs.proprio.as_ref().unwrap())
        );
        assert!(parsed.action.equal(&batch.action));
        assert!(parsed.discount.equal(&batch.discount));
        assert!(parsed.obs.state.is_none());
        assert_eq!(parsed.len(), 4);
    }

    #[test]
    fn status_schema_and_hash_are_checked() {
        let (_, mut header, bytes) = encoded();
        header.status = batch_status::TIMEOUT;
        assert_eq!(
            parse_transitions(&header, &bytes, &spec()).unwrap_err(),
            BatchError::Timeout
        );
        header.status = batch_status::REJECTED;
        header.detail = 7;
        assert_eq!(
            parse_transitions(&header, &bytes, &spec()).unwrap_err(),
            BatchError::Rejected(7)
        );
        header.status = batch_status::OK;
        header.layout_hash = 1;
        assert!(matches!(
            parse_transitions(&header, &bytes, &spec()),
            Err(BatchError::LayoutHash { .. })
        ));
        header.layout_hash = 0xabc;
        header.schema_version = 99;
        assert_eq!(
            parse_transitions(&header, &bytes, &spec()).unwrap_err(),
            BatchError::Schema { got: 99 }
        );
    }

    #[test]
    fn bad_descriptors_are_refused_by_name() {
        let (_, header, bytes) = encoded();
        let parse = |h: &BatchHeader, b: &[u8]| parse_transitions(h, b, &spec()).unwrap_err();
        let mut h = header;
        h.total_bytes += 1;
        assert!(matches!(parse(&h, &bytes), BatchError::TotalBytes { .. }));
        let mut h = header;
        h.arrays[1].offset += 2;
        assert!(
            matches!(parse(&h, &bytes), BatchError::Misaligned { ref name, .. } if name == "proprio")
        );
        let mut h = header;
        h.arrays[0].shape[0] = 400;
        assert!(
            matches!(parse(&h, &bytes), BatchError::OutOfBounds { ref name, .. } if name == "obs")
        );
        let mut h = header;
        h.arrays[0].shape[0] = u32::MAX;
        h.arrays[0].shape[1] = u32::MAX;
        assert!(
            matches!(parse(&h, &bytes), BatchError::OutOfBounds { .. }),
            "overflow is caught"
        );
        let mut h = header;
        h.arrays[5].dtype = 9;
        assert!(matches!(
            parse(&h, &bytes),
            BatchError::UnknownDtype { dtype: 9, .. }
        ));
        let mut h = header;
        h.arrays[5].dtype = dtype::U8;
        assert!(matches!(parse(&h, &bytes), BatchError::WrongDtype { .. }));
        let mut h = header;
        h.arrays[1].name = h.arrays[0].name;
        assert!(matches!(parse(&h, &bytes), BatchError::Duplicate { .. }));
        let mut h = header;
        h.arrays[2].name[0] = 0xff;
        assert!(matches!(
            parse(&h, &bytes),
            BatchError::BadName { index: 2 }
        ));
        let mut h = header;
        h.arrays[4].ndim = 1;
        assert!(
            matches!(parse(&h, &bytes), BatchError::BadDims { .. }),
            "unused dims must be 0"
        );
        let mut h = header;
        h.array_count = 17;
        assert!(matches!(parse(&h, &bytes), BatchError::ArrayCount { .. }));
        let mut h = header;
        h.array_count = 4; // drops action, reward, discount
        assert_eq!(parse(&h, &bytes), BatchError::Missing("action"));
        let mut wrong = spec();
        wrong.dims.proprio = 5;
        assert!(matches!(
            parse_transitions(&header, &bytes, &wrong),
            Err(BatchError::WrongShape { ref name, .. }) if name == "proprio"
        ));
        wrong = spec();
        wrong.modalities.push(Modality::State);
        assert_eq!(
            parse_transitions(&header, &bytes, &wrong).unwrap_err(),
            BatchError::Missing("state")
        );
    }

    #[test]
    fn non_finite_rewards_are_refused() {
        let mut batch = sample_batch();
        batch.reward = Tensor::from_slice(&[0.0f32, f32::NAN, 1.0, 2.0]);
        let (header, bytes) = encode_arrays(&batch_arrays(&batch), 0xabc);
        assert_eq!(
            parse_transitions(&header, &bytes, &spec()).unwrap_err(),
            BatchError::NonFinite {
                name: "reward".into()
            }
        );
    }

    /// Property tests (proptest) over random headers and bytes and over random mutations of
    /// a valid response: `parse_transitions` never panics or reads out of bounds, accepts
    /// the valid response, every batch it accepts is what the bytes hold (every required
    /// array present once, in bounds, finite), and every refusal's reason is true of the
    /// input.
    mod fuzz {
        use super::*;
        use proptest::prelude::*;

        fn plain_name(desc: &ArrayDesc) -> Option<String> {
            let end = desc
                .name
                .iter()
                .position(|&b| b == 0)
                .unwrap_or(ARRAY_NAME_LEN);
            let ok = end > 0
                && desc.name[..end].iter().all(u8::is_ascii_graphic)
                && desc.name[end..].iter().all(|&b| b == 0);
            ok.then(|| String::from_utf8_lossy(&desc.name[..end]).into_owned())
        }

        fn named<'a>(header: &'a BatchHeader, name: &str) -> Vec<&'a ArrayDesc> {
            let count = (header.array_count as usize).min(MAX_ARRAYS);
            header.arrays[..count]
                .iter()
                .filter(|d| plain_name(d).as_deref() == Some(name))
                .collect()
        }

        fn shape_of(desc: &ArrayDesc) -> Vec<i64> {
            desc.shape[..(desc.ndim as usize).min(MAX_DIMS)]
                .iter()
                .map(|&d| i64::from(d))
                .collect()
        }

        fn f32s(bytes: &[u8]) -> impl Iterator<Item = f32> + '_ {
            bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        }

        /// Every required array of `spec`: name, dtype, shape.
        fn required(spec: &BatchSpec) -> Vec<(&'static str, u32, Vec<i64>)> {
            let b = spec.batch as i64;
            let image = spec.dims.image.map_or(vec![], |(c, h, w)| vec![b, c, h, w]);
            vec![
                (names::OBS, dtype::U8, image.clone()),
                (names::NEXT_OBS, dtype::U8, image),
                (names::PROPRIO, dtype::F32, vec![b, spec.dims.proprio]),
                (names::NEXT_PROPRIO, dtype::F32, vec![b, spec.dims.proprio]),
                (names::ACTION, dtype::F32, vec![b, spec.dims.action]),
                (names::REWARD, dtype::F32, vec![b]),
                (names::DISCOUNT, dtype::F32, vec![b]),
            ]
        }

        /// An accepted batch holds exactly the bytes its descriptors point at.
        fn accepted_is_sound(
            header: &BatchHeader,
            bytes: &[u8],
            spec: &BatchSpec,
            batch: &TransitionBatch,
        ) -> Result<(), TestCaseError> {
            prop_assert_eq!(header.schema_version, SCHEMA_VERSION);
            prop_assert_eq!(header.status, batch_status::OK);
            prop_assert_eq!(header.layout_hash, spec.layout_hash);
            prop_assert!(header.array_count as usize <= MAX_ARRAYS);
            prop_assert!(header.total_bytes <= bytes.len() as u64);
            let tensors = [
                batch.obs.image.as_ref(),
                batch.next_obs.image.as_ref(),
                batch.obs.proprio.as_ref(),
                batch.next_obs.proprio.as_ref(),
                Some(&batch.action),
                Some(&batch.reward),
                Some(&batch.discount),
            ];
            for ((name, kind, shape), tensor) in required(spec).into_iter().zip(tensors) {
                let found = named(header, name);
                prop_assert_eq!(found.len(), 1, "{} found {} times", name, found.len());
                let desc = found[0];
                prop_assert_eq!(desc.dtype, kind);
                prop_assert_eq!(&shape_of(desc), &shape);
                let element = dtype::size(kind).unwrap_or(1);
                let len = shape.iter().product::<i64>() as u64 * element as u64;
                prop_assert!(
                    desc.offset.is_multiple_of(element as u64)
                        && desc.offset + len <= header.total_bytes
                );
                let data = &bytes[desc.offset as usize..(desc.offset + len) as usize];
                let tensor =
                    tensor.ok_or_else(|| TestCaseError::fail(format!("{name} not parsed")))?;
                prop_assert_eq!(tensor.size(), shape);
                let mut copied = vec![0u8; len as usize];
                tensor.copy_data_u8(&mut copied, tensor.numel());
                prop_assert!(copied == data, "{} differs from its bytes", name);
                if kind == dtype::F32 {
                    prop_assert!(f32s(data).all(f32::is_finite));
                }
            }
            Ok(())
        }

        /// Whether what a refusal says is true of the input.
        fn reason_is_true(
            header: &BatchHeader,
            bytes: &[u8],
            spec: &BatchSpec,
            error: &BatchError,
        ) -> bool {
            let count = header.array_count as usize;
            let any = |name: &str, test: &dyn Fn(&ArrayDesc) -> bool| {
                named(header, name).into_iter().any(test)
            };
            match error {
                // The header comes beside the bytes: nothing is decoded, so never short.
                BatchError::Short(_) => false,
                BatchError::Schema { got } => {
                    *got == header.schema_version && *got != SCHEMA_VERSION
                }
                BatchError::Timeout => header.status == batch_status::TIMEOUT,
                BatchError::Rejected(detail) => {
                    header.status == batch_status::REJECTED && *detail == header.detail
                }
                BatchError::Shutdown => header.status == batch_status::SHUTDOWN,
                BatchError::UnknownStatus(status) => {
                    *status == header.status && *status > batch_status::SHUTDOWN
                }
                BatchError::LayoutHash { expected, got } => {
                    *got == header.layout_hash && *expected == spec.layout_hash && got != expected
                }
                BatchError::ArrayCount { count: c } => {
                    *c == header.array_count && count > MAX_ARRAYS
                }
                BatchError::TotalBytes { claimed, actual } => {
                    *claimed == header.total_bytes
                        && *actual == bytes.len()
                        && *claimed > *actual as u64
                }
                BatchError::BadName { index } => {
                    *index < count && plain_name(&header.arrays[*index]).is_none()
                }
                BatchError::Duplicate { name } => named(header, name).len() >= 2,
                BatchError::UnknownDtype { name, dtype: kind } => {
                    dtype::size(*kind).is_none() && any(name, &|d| d.dtype == *kind)
                }
                BatchError::WrongDtype {
                    name,
                    expected,
                    got,
                } => got != expected && any(name, &|d| d.dtype == *got),
                BatchError::BadDims { name, ndim } => any(name, &|d| {
                    d.ndim == *ndim
                        && (*ndim as usize > MAX_DIMS
                            || d.shape[*ndim as usize..].iter().any(|&x| x != 0))
                }),
                BatchError::WrongShape {
                    name,
                    expected,
                    got,
                } => got != expected && any(name, &|d| shape_of(d) == *got),
                BatchError::Misaligned {
                    name,
                    offset,
                    align,
                } => !offset.is_multiple_of(*align as u64) && any(name, &|d| d.offset == *offset),
                BatchError::OutOfBounds {
                    name,
                    start,
                    end,
                    total,
                } => {
                    *total == header.total_bytes
                        && end > total
                        && any(name, &|d| d.offset == *start)
                }
                BatchError::Missing(name) => named(header, name).is_empty(),
                BatchError::NonFinite { name } => {
                    let found = named(header, name);
                    found.len() == 1 && {
                        let desc = found[0];
                        let len = shape_of(desc).iter().product::<i64>() as usize * 4;
                        let start = desc.offset as usize;
                        bytes
                            .get(start..start + len)
                            .is_some_and(|data| f32s(data).any(|v| !v.is_finite()))
                    }
                }
            }
        }

        fn check(
            header: &BatchHeader,
            bytes: &[u8],
            spec: &BatchSpec,
        ) -> Result<(), TestCaseError> {
            match parse_transitions(header, bytes, spec) {
                Ok(batch) => accepted_is_sound(header, bytes, spec, &batch),
                Err(error) => {
                    prop_assert!(
                        reason_is_true(header, bytes, spec, &error),
                        "untrue reason {:?}",
                        error
                    );
                    prop_assert!(!error.to_string().is_empty());
                    Ok(())
                }
            }
        }

        /// One edit of a response: a header field, a descriptor field, the bytes.
        #[derive(Debug, Clone)]
        enum Mutation {
            Status(u32),
            Schema(u32),
            Hash(u64),
            ArrayCount(u32),
            TotalBytes(u64),
            NameByte {
                array: usize,
                at: usize,
                value: u8,
            },
            CopyName {
                from: usize,
                to: usize,
            },
            Dtype {
                array: usize,
                value: u32,
            },
            Ndim {
                array: usize,
                value: u32,
            },
            Shape {
                array: usize,
                dim: usize,
                value: u32,
            },
            Offset {
                array: usize,
                value: u64,
            },
            OffsetBy {
                array: usize,
                delta: i64,
            },
            TruncateBytes(usize),
            FlipByte {
                at: usize,
                xor: u8,
            },
            SetF32 {
                at: usize,
                bits: u32,
            },
        }

        fn arb_mutation() -> BoxedStrategy<Mutation> {
            let small = || prop_oneof![0u32..20, any::<u32>()];
            prop_oneof![
                (0u32..6).prop_map(Mutation::Status),
                any::<u32>().prop_map(Mutation::Schema),
                any::<u64>().prop_map(Mutation::Hash),
                prop_oneof![0u32..20, any::<u32>()].prop_map(Mutation::ArrayCount),
                prop_oneof![0u64..20_000, any::<u64>()].prop_map(Mutation::TotalBytes),
                (0usize..16, 0usize..ARRAY_NAME_LEN, any::<u8>())
                    .prop_map(|(array, at, value)| Mutation::NameByte { array, at, value }),
                (0usize..16, 0usize..16).prop_map(|(from, to)| Mutation::CopyName { from, to }),
                (0usize..16, 0u32..5).prop_map(|(array, value)| Mutation::Dtype { array, value }),
                (0usize..16, prop_oneof![0u32..8, any::<u32>()])
                    .prop_map(|(array, value)| Mutation::Ndim { array, value }),
                (0usize..16, 0usize..MAX_DIMS, small())
                    .prop_map(|(array, dim, value)| Mutation::Shape { array, dim, value }),
                (0usize..16, prop_oneof![0u64..20_000, any::<u64>()])
                    .prop_map(|(array, value)| Mutation::Offset { array, value }),
                (0usize..16, -64i64..64)
                    .prop_map(|(array, delta)| Mutation::OffsetBy { array, delta }),
                (1usize..4096).prop_map(Mutation::TruncateBytes),
                (any::<usize>(), 1u8..=255).prop_map(|(at, xor)| Mutation::FlipByte { at, xor }),
                (
                    any::<usize>(),
                    prop_oneof![
                        Just(f32::NAN.to_bits()),
                        Just(f32::INFINITY.to_bits()),
                        any::<u32>()
                    ]
                )
                    .prop_map(|(at, bits)| Mutation::SetF32 { at, bits }),
            ]
            .boxed()
        }

        fn apply(mutation: &Mutation, header: &mut BatchHeader, bytes: &mut Vec<u8>) {
            match *mutation {
                Mutation::Status(v) => header.status = v,
                Mutation::Schema(v) => header.schema_version = v,
                Mutation::Hash(v) => header.layout_hash = v,
                Mutation::ArrayCount(v) => header.array_count = v,
                Mutation::TotalBytes(v) => header.total_bytes = v,
                Mutation::NameByte { array, at, value } => header.arrays[array].name[at] = value,
                Mutation::CopyName { from, to } => {
                    header.arrays[to].name = header.arrays[from].name
                }
                Mutation::Dtype { array, value } => header.arrays[array].dtype = value,
                Mutation::Ndim { array, value } => header.arrays[array].ndim = value,
                Mutation::Shape { array, dim, value } => header.arrays[array].shape[dim] = value,
                Mutation::Offset { array, value } => header.arrays[array].offset = value,
                Mutation::OffsetBy { array, delta } => {
                    let offset = &mut header.arrays[array].offset;
                    *offset = offset.saturating_add_signed(delta);
                }
                Mutation::TruncateBytes(n) => bytes.truncate(bytes.len().saturating_sub(n)),
                Mutation::FlipByte { at, xor } => {
                    let len = bytes.len();
                    if len > 0 {
                        bytes[at % len] ^= xor;
                    }
                }
                Mutation::SetF32 { at, bits } => {
                    // Into one of the f32 arrays (action, reward, discount, proprio), 4-aligned.
                    let f32_arrays: Vec<&ArrayDesc> = header.arrays
                        [..(header.array_count as usize).min(MAX_ARRAYS)]
                        .iter()
                        .filter(|d| d.dtype == dtype::F32)
                        .collect();
                    if let Some(desc) = f32_arrays.get(at % f32_arrays.len().max(1)) {
                        let n = shape_of(desc).iter().product::<i64>().max(1) as u64;
                        let offset = (desc.offset + 4 * ((at as u64 / 7) % n)) as usize;
                        if let Some(slot) = bytes.get_mut(offset..offset + 4) {
                            slot.copy_from_slice(&bits.to_le_bytes());
                        }
                    }
                }
            }
        }

        fn arb_desc() -> impl Strategy<Value = ArrayDesc> {
            let name = prop_oneof![
                prop::sample::select(vec![
                    "obs",
                    "next_obs",
                    "proprio",
                    "next_proprio",
                    "action",
                    "reward",
                    "discount",
                    "key"
                ])
                .prop_map(|n| {
                    let mut name = [0u8; ARRAY_NAME_LEN];
                    name[..n.len()].copy_from_slice(n.as_bytes());
                    name
                }),
                any::<[u8; ARRAY_NAME_LEN]>(),
            ];
            (
                name,
                0u32..5,
                prop_oneof![1u32..5, any::<u32>()],
                prop::array::uniform6(prop_oneof![0u32..10, Just(4u32), Just(8u32), any::<u32>()]),
                prop_oneof![(0u64..512).prop_map(|x| x * 8), any::<u64>()],
            )
                .prop_map(|(name, dtype, ndim, shape, offset)| ArrayDesc {
                    name,
                    dtype,
                    ndim,
                    shape,
                    offset,
                })
        }

        proptest! {
            #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

            #[test]
            fn random_headers_and_bytes_are_parsed_soundly_or_refused_with_a_true_reason(
                status in prop_oneof![3 => Just(batch_status::OK), 1 => 0u32..6],
                schema_ok in prop::bool::weighted(0.9),
                hash_ok in prop::bool::weighted(0.9),
                count in prop_oneof![0u32..17, any::<u32>()],
                descs in prop::collection::vec(arb_desc().boxed(), MAX_ARRAYS),
                total in prop_oneof![0u64..4096, any::<u64>()],
                bytes in prop::collection::vec(any::<u8>(), 0..4096),
            ) {
                let spec = spec();
                let header = BatchHeader {
                    schema_version: if schema_ok { SCHEMA_VERSION } else { SCHEMA_VERSION + 1 },
                    status,
                    array_count: count,
                    detail: 3,
                    request_id: 0,
                    layout_hash: if hash_ok { spec.layout_hash } else { !spec.layout_hash },
                    total_bytes: total,
                    arrays: std::array::from_fn(|i| descs[i]),
                };
                check(&header, &bytes, &spec)?;
            }

            #[test]
            fn the_valid_response_parses_and_every_mutation_is_parsed_soundly_or_refused_with_a_true_reason(
                mutations in prop::collection::vec(arb_mutation(), 1..4),
            ) {
                let (_, header, bytes) = encoded();
                let spec = spec();
                let parsed = parse_transitions(&header, &bytes, &spec);
                prop_assert!(parsed.is_ok(), "{:?}", parsed.err());
                check(&header, &bytes, &spec)?;
                let (mut header, mut bytes) = (header, bytes);
                for mutation in &mutations {
                    apply(mutation, &mut header, &mut bytes);
                    check(&header, &bytes, &spec)?;
                }
            }
        }
    }
}
