//! The encoding of a message: magic, version, then the bincode body, with the checks
//! that reject oversize input, another version and trailing bytes.

use super::{Message, PROTOCOL_VERSION};

/// Largest encoded message accepted, bytes. The biggest real message (a plan of the full
/// satellite problem) is ~5 KiB; anything near this limit is a corrupt or hostile peer.
pub const MAX_MESSAGE_BYTES: usize = 16 << 20;
const MAGIC: [u8; 2] = *b"DC";

/// Why bytes are not a message.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    /// Longer than [`MAX_MESSAGE_BYTES`].
    #[error("message of {0} bytes exceeds the limit of {MAX_MESSAGE_BYTES}")]
    TooLarge(usize),
    /// Does not start with the protocol magic.
    #[error("not a dyncoop message (bad magic)")]
    BadMagic,
    /// Sent by a peer speaking another protocol version.
    #[error("protocol version {got}, this build speaks {PROTOCOL_VERSION}")]
    Version {
        /// The peer's version.
        got: u16,
    },
    /// The body does not decode.
    #[error("malformed message: {0}")]
    Malformed(String),
    /// Bytes left after the message.
    #[error("{0} trailing bytes after the message")]
    Trailing(usize),
    /// Without the run's secret (sent by a process the launcher did not start).
    #[error("without the run's secret")]
    Unauthenticated,
}

fn config() -> impl bincode::config::Config {
    bincode::config::standard().with_limit::<MAX_MESSAGE_BYTES>()
}

/// Encode a message: magic, version (little endian), then the bincode body.
pub fn encode(msg: &Message) -> Vec<u8> {
    let mut out = Vec::with_capacity(64);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
    out.extend(bincode::serde::encode_to_vec(msg, config()).expect("messages always encode"));
    out
}

/// Decode bytes produced by [`encode`], rejecting oversize input, another version and
/// trailing bytes.
pub fn decode(bytes: &[u8]) -> Result<Message, DecodeError> {
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(DecodeError::TooLarge(bytes.len()));
    }
    if bytes.len() < 4 || bytes[..2] != MAGIC {
        return Err(DecodeError::BadMagic);
    }
    let got = u16::from_le_bytes([bytes[2], bytes[3]]);
    if got != PROTOCOL_VERSION {
        return Err(DecodeError::Version { got });
    }
    let (msg, used): (Message, usize) = bincode::serde::decode_from_slice(&bytes[4..], config())
        .map_err(|e| DecodeError::Malformed(e.to_string()))?;
    if used != bytes.len() - 4 {
        return Err(DecodeError::Trailing(bytes.len() - 4 - used));
    }
    if msg.header.version != PROTOCOL_VERSION {
        return Err(DecodeError::Version {
            got: msg.header.version,
        });
    }
    Ok(msg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Header, Payload, Proposal};

    fn sample() -> Message {
        Message {
            header: Header {
                version: PROTOCOL_VERSION,
                run: 7,
                sender: 3,
                epoch: 1,
                step: 12,
                outer: 2,
                inner: 39,
                sent_at_us: 5,
            },
            payload: Payload::Proposal(Proposal {
                to: 2,
                values: vec![0.1, -2.5e-7, f64::MAX],
            }),
        }
    }

    #[test]
    fn encode_decode_roundtrip_works() {
        let m = sample();
        assert_eq!(decode(&encode(&m)).unwrap(), m);
    }

    #[test]
    fn decode_rejects_trailing_version_and_garbage_works() {
        let mut b = encode(&sample());
        b.push(0);
        assert_eq!(decode(&b), Err(DecodeError::Trailing(1)));
        let mut b = encode(&sample());
        b[2] = 99;
        assert!(matches!(decode(&b), Err(DecodeError::Version { got: 99 })));
        assert_eq!(decode(b"xx"), Err(DecodeError::BadMagic));
        let b = encode(&sample());
        assert!(matches!(
            decode(&b[..b.len() - 3]),
            Err(DecodeError::Malformed(_))
        ));
        assert!(matches!(
            decode(&vec![0u8; MAX_MESSAGE_BYTES + 1]),
            Err(DecodeError::TooLarge(_))
        ));
    }
}
