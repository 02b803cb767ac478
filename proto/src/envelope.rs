//! The one envelope every binary message travels in, and the only place that knows bincode.
//!
//! ```text
//! offset 0  "BG"            magic: this is a Bodyguard message
//!        2  u16 LE          protocol version (PROTOCOL_VERSION)
//!        4  u8              message kind
//!        5  u64 LE          fingerprint of the scenario and network shapes
//!       13  bincode body    (bincode 2.0.1, standard config, 256 MiB decode limit)
//! ```
//!
//! Decoding checks all three header fields before touching the body and reports each kind of
//! failure as its own `WireError`, so receivers can count and log them separately. Moving to
//! another bincode-compatible crate touches only this file.
//!
//! Version 2 bound every message of the protocol to the learner's run incarnation and the
//! actor's session (see `wire`); a kind whose body has not changed since an older version
//! (`Kind::since`) still decodes from it, so `policy.bin` files written by version 1 load.

use serde::{de::DeserializeOwned, Serialize};

pub const PROTOCOL_VERSION: u16 = 3;
const MAGIC: [u8; 2] = *b"BG";
pub const HEADER_LEN: usize = 13;
/// The largest body a receiver will allocate for; a length prefix beyond it is an error.
const DECODE_LIMIT: usize = 256 << 20;

fn bincode_config() -> impl bincode::config::Config {
    bincode::config::standard().with_limit::<DECODE_LIMIT>()
}

/// What a message is, so that a message sent on the wrong topic is refused, not misread.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Kind {
    Transitions = 1,
    Weights = 2,
    Hello = 3,
    Welcome = 4,
    Credit = 5,
    WeightsUpdate = 6,
    WeightsRequest = 7,
}

impl Kind {
    /// The oldest protocol version whose body of this kind reads as this build's.
    pub fn since(self) -> u16 {
        match self {
            // `PolicyWeights` alone (policy files) is unchanged since version 1.
            Kind::Weights => 1,
            // Version 3 added the labels of visited states.
            Kind::Transitions => 3,
            _ => 2,
        }
    }
}

/// A type that travels in the envelope.
pub trait Message: Serialize + DeserializeOwned {
    const KIND: Kind;
}

impl Message for crate::wire::TransitionBatch {
    const KIND: Kind = Kind::Transitions;
}

impl Message for crate::wire::PolicyWeights {
    const KIND: Kind = Kind::Weights;
}

impl Message for crate::wire::Hello {
    const KIND: Kind = Kind::Hello;
}

impl Message for crate::wire::Welcome {
    const KIND: Kind = Kind::Welcome;
}

impl Message for crate::wire::Credit {
    const KIND: Kind = Kind::Credit;
}

impl Message for crate::wire::WeightsUpdate {
    const KIND: Kind = Kind::WeightsUpdate;
}

impl Message for crate::wire::WeightsRequest {
    const KIND: Kind = Kind::WeightsRequest;
}

/// Why bytes were not accepted as a message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    #[error("message too short: {0} bytes, the header alone is {HEADER_LEN}")]
    Truncated(usize),
    #[error("not a Bodyguard message (bad magic bytes)")]
    BadMagic,
    #[error("protocol version {got}, this build speaks {expected}")]
    Version { got: u16, expected: u16 },
    #[error("message kind {got}, expected {expected}")]
    Kind { got: u8, expected: u8 },
    #[error(
        "fingerprint {got:016x}, expected {expected:016x}: the peer runs another scenario or network shape"
    )]
    Fingerprint { got: u64, expected: u64 },
    #[error("body does not decode: {0}")]
    Body(String),
    #[error("{0} bytes left over after the body")]
    TrailingBytes(usize),
}

impl WireError {
    /// A short stable label, for counters and "logged once per kind" bookkeeping.
    pub fn label(&self) -> &'static str {
        match self {
            WireError::Truncated(_) => "truncated",
            WireError::BadMagic => "bad_magic",
            WireError::Version { .. } => "version",
            WireError::Kind { .. } => "kind",
            WireError::Fingerprint { .. } => "fingerprint",
            WireError::Body(_) | WireError::TrailingBytes(_) => "undecodable",
        }
    }
}

/// The header fields of a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub version: u16,
    pub kind: u8,
    pub fingerprint: u64,
}

/// Encodes `message` for peers of `fingerprint`.
pub fn encode<M: Message>(message: &M, fingerprint: u64) -> Vec<u8> {
    let mut out = Vec::with_capacity(4096);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
    out.push(M::KIND as u8);
    out.extend_from_slice(&fingerprint.to_le_bytes());
    bincode::serde::encode_into_std_write(message, &mut out, bincode_config())
        .expect("encoding into a Vec cannot fail");
    out
}

/// Reads the header without checking it against anything.
pub fn header(bytes: &[u8]) -> Result<Header, WireError> {
    if bytes.len() < HEADER_LEN {
        return Err(WireError::Truncated(bytes.len()));
    }
    if bytes[..2] != MAGIC {
        return Err(WireError::BadMagic);
    }
    Ok(Header {
        version: u16::from_le_bytes([bytes[2], bytes[3]]),
        kind: bytes[4],
        fingerprint: u64::from_le_bytes(bytes[5..13].try_into().expect("8 bytes")),
    })
}

/// Decodes a message of type `M` sent by a peer of `fingerprint`.
pub fn decode<M: Message>(bytes: &[u8], fingerprint: u64) -> Result<M, WireError> {
    let h = header(bytes)?;
    if !(M::KIND.since()..=PROTOCOL_VERSION).contains(&h.version) {
        return Err(WireError::Version { got: h.version, expected: PROTOCOL_VERSION });
    }
    if h.kind != M::KIND as u8 {
        return Err(WireError::Kind { got: h.kind, expected: M::KIND as u8 });
    }
    if h.fingerprint != fingerprint {
        return Err(WireError::Fingerprint { got: h.fingerprint, expected: fingerprint });
    }
    let body = &bytes[HEADER_LEN..];
    let (message, used) = bincode::serde::decode_from_slice(body, bincode_config())
        .map_err(|e| WireError::Body(e.to_string()))?;
    if used != body.len() {
        return Err(WireError::TrailingBytes(body.len() - used));
    }
    Ok(message)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{Layer, MlpWeights, PolicyWeights, TransitionBatch};

    fn batch() -> TransitionBatch {
        TransitionBatch {
            actor: "actor-1".into(),
            incarnation: 0xfeed,
            session: 0xbeef,
            seq: 9,
            sent: 1,
            agents: 1,
            obs_dim: 2,
            act_dim: 1,
            observations: vec![0.25, -1.5, 3.0, 4.0].into(),
            obs_row: vec![0],
            next_obs_row: vec![1],
            actions: vec![0.75].into(),
            rewards: vec![-0.5].into(),
            terminal: vec![false],
            env: vec![2],
            episode: vec![11],
            policy_version: vec![4],
            labels: vec![0.5].into(),
            episodes: vec![],
        }
    }

    #[test]
    fn messages_round_trip() {
        let b = batch();
        assert_eq!(decode::<TransitionBatch>(&encode(&b, 42), 42).unwrap(), b);
        let w = PolicyWeights {
            version: 3,
            agents: vec![MlpWeights {
                layers: vec![Layer {
                    inputs: 2,
                    outputs: 1,
                    weight: vec![0.5, -0.25].into(),
                    bias: vec![0.1].into(),
                }],
            }],
        };
        assert_eq!(decode::<PolicyWeights>(&encode(&w, 7), 7).unwrap(), w);
    }

    #[test]
    fn wrong_version_is_refused() {
        let mut bytes = encode(&batch(), 42);
        bytes[2] = 99;
        assert_eq!(
            decode::<TransitionBatch>(&bytes, 42).unwrap_err(),
            WireError::Version { got: 99, expected: PROTOCOL_VERSION }
        );
    }

    #[test]
    fn only_kinds_unchanged_since_an_older_version_decode_from_it() {
        let w = PolicyWeights { version: 3, agents: vec![] };
        let mut old = encode(&w, 7);
        old[2..4].copy_from_slice(&1u16.to_le_bytes());
        assert_eq!(decode::<PolicyWeights>(&old, 7).unwrap(), w, "a version-1 policy file");
        let mut old = encode(&batch(), 42);
        old[2..4].copy_from_slice(&1u16.to_le_bytes());
        assert_eq!(
            decode::<TransitionBatch>(&old, 42).unwrap_err(),
            WireError::Version { got: 1, expected: PROTOCOL_VERSION }
        );
    }

    #[test]
    fn wrong_fingerprint_is_refused() {
        let bytes = encode(&batch(), 41);
        assert!(matches!(decode::<TransitionBatch>(&bytes, 42), Err(WireError::Fingerprint { got: 41, .. })));
    }

    #[test]
    fn wrong_kind_is_refused() {
        let bytes = encode(&batch(), 42);
        assert!(matches!(decode::<PolicyWeights>(&bytes, 42), Err(WireError::Kind { got: 1, expected: 2 })));
    }

    #[test]
    fn truncated_envelopes_are_refused_at_every_length() {
        let bytes = encode(&batch(), 42);
        for len in 0..bytes.len() {
            let err = decode::<TransitionBatch>(&bytes[..len], 42).unwrap_err();
            assert!(matches!(err, WireError::Truncated(_) | WireError::Body(_)), "length {len}: {err:?}");
        }
    }

    #[test]
    fn random_bytes_never_decode() {
        let mut state = 0x1234_5678u64;
        for len in [0usize, 5, 13, 64, 1000] {
            let bytes: Vec<u8> = (0..len)
                .map(|_| {
                    state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    (state >> 56) as u8
                })
                .collect();
            assert!(decode::<TransitionBatch>(&bytes, 42).is_err());
        }
    }

    #[test]
    fn a_valid_header_with_a_garbage_body_is_refused() {
        let mut bytes = encode(&batch(), 42);
        bytes.truncate(HEADER_LEN);
        bytes.extend_from_slice(&[0xff; 40]);
        assert!(matches!(decode::<TransitionBatch>(&bytes, 42), Err(WireError::Body(_))));
    }
}
