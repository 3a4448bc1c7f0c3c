//! The bridge's messages on the wire between hosts: what an actor host sends the hub
//! ([`Up`]: its actors' steps, which of them are alive, their finished episodes) and what
//! the hub sends every actor host ([`Down`]: weights, replay stats, shutdown), and the
//! hub's answer to a joining host ([`Hello`]).
//!
//! A message is `MAGIC`, the wire [`SCHEMA_VERSION`], the length of its metadata, the
//! metadata (bincode: the typed headers of `mmrl_shared::wire`), then the raw bytes the
//! metadata describes (step payloads, weights as little-endian f32), so that the bulk is
//! copied once and never walked element by element. Decoding checks every length against
//! the message before it slices: the bytes come from another machine.

use mmrl_shared::wire::{EpisodeStats, ReplayStats, SCHEMA_VERSION, StepHeader, WeightsHeader};
use serde::{Deserialize, Serialize};

/// The first four bytes of every message.
const MAGIC: [u8; 4] = *b"MMRB";
/// Magic, schema version, metadata length.
const PREFIX_BYTES: usize = 4 + 4 + 4;
/// Largest metadata a message may carry (headers of a batch of steps, never the bulk).
const MAX_META_BYTES: usize = 4 << 20;

/// Why a message was refused.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum CodecError {
    /// Shorter than the prefix, or than the lengths it announces.
    #[error("message of {got} bytes, expected {want}")]
    Length {
        /// Bytes in the message.
        got: usize,
        /// Bytes its prefix and metadata announce.
        want: usize,
    },
    /// Not a bridge message (its first bytes are not the magic).
    #[error("not an mmrl bridge message")]
    Magic,
    /// Written by a build of another wire schema.
    #[error("bridge message of wire schema {got}, this build speaks {SCHEMA_VERSION}")]
    Schema {
        /// The sender's schema version.
        got: u32,
    },
    /// The metadata does not decode as the expected message.
    #[error("bridge message metadata: {0}")]
    Meta(String),
}

/// What an actor host sends the hub.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Up {
    /// Steps of the host's actors, in the order the bridge received them; step `i`'s payload
    /// is `payload_bytes[i]` bytes of the bulk, in order.
    Steps {
        /// The headers, as the actors wrote them.
        headers: Vec<StepHeader>,
        /// Each step's payload length.
        payload_bytes: Vec<u32>,
    },
    /// The host's actors whose process is alive now (sent every second, and at once when
    /// the set changes): an actor missing from it, or a host not heard from, is gone.
    Alive {
        /// Actor indices.
        actors: Vec<u32>,
    },
    /// Finished episodes of the host's actors.
    Episodes(Vec<EpisodeStats>),
}

/// What the hub sends every actor host.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Down {
    /// A new weights version; the bulk is its `parameter_count` f32s.
    Weights(WeightsHeader),
    /// The replay's newest stats (the run's env-step count for the actors).
    Stats(ReplayStats),
    /// The run is over: every process of the host stops.
    Shutdown,
}

/// The hub's answer to a joining actor host: the run's spec, to refuse a host whose env
/// differs before any step flows.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Hello {
    /// The run id.
    pub run_id: String,
    /// `EnvSpec::layout_hash` of the hub's spec.
    pub layout_hash: u64,
    /// `mmrl_shared::ipc::spec_summary` of it, printed beside the host's on a mismatch.
    pub spec_summary: String,
}

fn config() -> impl bincode::config::Config {
    bincode::config::standard()
        .with_little_endian()
        .with_fixed_int_encoding()
}

/// Encodes `meta` and the bulk `parts` (concatenated) into one message.
pub fn encode<M: Serialize>(meta: &M, parts: &[&[u8]]) -> Result<Vec<u8>, CodecError> {
    let bulk: usize = parts.iter().map(|p| p.len()).sum();
    let mut out = head(meta, bulk)?;
    for part in parts {
        out.extend_from_slice(part);
    }
    Ok(out)
}

/// The start of a message of `meta` (prefix and metadata), with room for `bulk` more
/// bytes: followed by the bulk, it is [`encode`]'s message. A sender that holds the bulk
/// in a buffer of its own sends the two as one message without copying the bulk again.
pub fn head<M: Serialize>(meta: &M, bulk: usize) -> Result<Vec<u8>, CodecError> {
    let meta = bincode::serde::encode_to_vec(meta, config())
        .map_err(|e| CodecError::Meta(e.to_string()))?;
    let mut out = Vec::with_capacity(PREFIX_BYTES + meta.len() + bulk);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&SCHEMA_VERSION.to_le_bytes());
    out.extend_from_slice(&(meta.len() as u32).to_le_bytes());
    out.extend_from_slice(&meta);
    Ok(out)
}

/// Decodes a message into its metadata and its bulk bytes.
pub fn decode<M: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<(M, &[u8]), CodecError> {
    if bytes.len() < PREFIX_BYTES {
        return Err(CodecError::Length {
            got: bytes.len(),
            want: PREFIX_BYTES,
        });
    }
    if bytes[..4] != MAGIC {
        return Err(CodecError::Magic);
    }
    let word =
        |at: usize| u32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]]);
    let schema = word(4);
    if schema != SCHEMA_VERSION {
        return Err(CodecError::Schema { got: schema });
    }
    let meta_len = word(8) as usize;
    if meta_len > MAX_META_BYTES || bytes.len() < PREFIX_BYTES + meta_len {
        return Err(CodecError::Length {
            got: bytes.len(),
            want: PREFIX_BYTES.saturating_add(meta_len),
        });
    }
    let meta_bytes = &bytes[PREFIX_BYTES..PREFIX_BYTES + meta_len];
    let (meta, used) = bincode::serde::decode_from_slice(meta_bytes, config())
        .map_err(|e| CodecError::Meta(e.to_string()))?;
    if used != meta_len {
        return Err(CodecError::Meta(format!(
            "{} bytes of metadata left over",
            meta_len - used
        )));
    }
    Ok((meta, &bytes[PREFIX_BYTES + meta_len..]))
}

/// Splits the bulk of an [`Up::Steps`] message into one payload per header; refuses a
/// message whose lengths do not add up to its bulk.
pub fn step_payloads<'a>(
    headers: &[StepHeader],
    payload_bytes: &[u32],
    bulk: &'a [u8],
) -> Result<Vec<&'a [u8]>, CodecError> {
    let total: usize = payload_bytes.iter().map(|&n| n as usize).sum();
    if headers.len() != payload_bytes.len() || total != bulk.len() {
        return Err(CodecError::Length {
            got: bulk.len(),
            want: total,
        });
    }
    let mut at = 0;
    Ok(payload_bytes
        .iter()
        .map(|&n| {
            let part = &bulk[at..at + n as usize];
            at += n as usize;
            part
        })
        .collect())
}

/// The little-endian bytes of `values` (the bulk of [`Down::Weights`]).
pub fn f32_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// The f32s of a weights bulk; refuses a bulk that is not `count` of them.
pub fn f32s(bulk: &[u8], count: u64) -> Result<Vec<f32>, CodecError> {
    let want = (count as usize).saturating_mul(4);
    if bulk.len() != want {
        return Err(CodecError::Length {
            got: bulk.len(),
            want,
        });
    }
    Ok(bulk
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(actor: u32, step_index: u32) -> StepHeader {
        StepHeader {
            actor,
            step_index,
            reward: 0.5,
            ..StepHeader::versioned()
        }
    }

    #[test]
    fn steps_round_trip_with_their_payloads_in_order() {
        let headers = vec![header(3, 0), header(4, 7)];
        let payloads: [&[u8]; 2] = [&[1, 2, 3], &[9; 5]];
        let message = encode(
            &Up::Steps {
                headers: headers.clone(),
                payload_bytes: vec![3, 5],
            },
            &payloads,
        )
        .unwrap();
        let (meta, bulk): (Up, _) = decode(&message).unwrap();
        let Up::Steps {
            headers: got,
            payload_bytes,
        } = meta
        else {
            panic!("{meta:?}")
        };
        assert_eq!(got, headers);
        assert_eq!(
            step_payloads(&got, &payload_bytes, bulk).unwrap(),
            payloads.to_vec()
        );
        // A head followed by the bulk (what an actor host sends, as two parts) is the same
        // message.
        let mut parts = head(
            &Up::Steps {
                headers,
                payload_bytes: vec![3, 5],
            },
            8,
        )
        .unwrap();
        parts.extend_from_slice(&payloads.concat());
        assert_eq!(parts, message);
    }

    #[test]
    fn weights_round_trip() {
        let values = [0.25f32, -1.0, 3.5];
        let header = WeightsHeader {
            version: 4,
            parameter_count: 3,
            ..Default::default()
        };
        let message = encode(&Down::Weights(header), &[&f32_bytes(&values)]).unwrap();
        let (meta, bulk): (Down, _) = decode(&message).unwrap();
        assert_eq!(meta, Down::Weights(header));
        assert_eq!(f32s(bulk, 3).unwrap(), values);
        assert!(matches!(
            f32s(bulk, 4),
            Err(CodecError::Length { got: 12, want: 16 })
        ));
    }

    #[test]
    fn malformed_messages_are_refused_with_the_reason() {
        let good = encode(&Up::Alive { actors: vec![1, 2] }, &[]).unwrap();
        assert!(matches!(
            decode::<Up>(&good[..5]),
            Err(CodecError::Length { .. })
        ));
        let mut magic = good.clone();
        magic[0] = b'X';
        assert_eq!(decode::<Up>(&magic).unwrap_err(), CodecError::Magic);
        let mut schema = good.clone();
        schema[4..8].copy_from_slice(&(SCHEMA_VERSION + 1).to_le_bytes());
        assert_eq!(
            decode::<Up>(&schema).unwrap_err(),
            CodecError::Schema {
                got: SCHEMA_VERSION + 1
            }
        );
        let mut long = good.clone();
        long[8..12].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(
            decode::<Up>(&long),
            Err(CodecError::Length { .. })
        ));
        assert!(matches!(decode::<Down>(&good), Err(CodecError::Meta(_))));
        // Payload lengths that do not add up to the bulk.
        let steps = encode(
            &Up::Steps {
                headers: vec![header(0, 0)],
                payload_bytes: vec![10],
            },
            &[&[0u8; 4]],
        )
        .unwrap();
        let (
            Up::Steps {
                headers,
                payload_bytes,
            },
            bulk,
        ) = decode::<Up>(&steps).unwrap()
        else {
            panic!()
        };
        assert_eq!(
            step_payloads(&headers, &payload_bytes, bulk).unwrap_err(),
            CodecError::Length { got: 4, want: 10 }
        );
    }
}
