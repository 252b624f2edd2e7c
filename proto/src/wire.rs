//! serde helpers for variable-length byte fields.
//!
//! Why not `serde_bytes`: its `Deserialize` goes through `deserialize_byte_buf` /
//! `deserialize_string`, which bincode 2 answers with `vec![0; claimed_len]` *before* checking that
//! the input holds that many bytes, so a 20-byte frame could make the receiver allocate hundreds of
//! MiB. These helpers ask for `deserialize_bytes` / `deserialize_str` instead, which bincode answers
//! with a borrowed slice of the input (checked against the remaining length), and copy it: a
//! decoded field is never larger than the frame it came from.
//!
//! The wire format is the same as `serde_bytes` and as a plain `Vec<u8>` in bincode (a varint
//! length, then the raw bytes); only the speed and the allocation bound differ.

use std::fmt;

use serde::de::{Deserializer, Error, SeqAccess, Visitor};
use serde::ser::Serializer;

/// `#[serde(with = "crate::wire::bytes")]` for `Vec<u8>`: one length-prefixed byte block.
pub mod bytes {
    use super::*;

    // serde's `with` calls this with `&Vec<u8>`.
    #[allow(clippy::ptr_arg)]
    pub fn serialize<S: Serializer>(v: &Vec<u8>, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(v)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        d.deserialize_bytes(BytesVisitor)
    }

    struct BytesVisitor;

    impl<'de> Visitor<'de> for BytesVisitor {
        type Value = Vec<u8>;

        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("a byte array")
        }

        fn visit_bytes<E: Error>(self, v: &[u8]) -> Result<Vec<u8>, E> {
            Ok(v.to_vec())
        }

        fn visit_byte_buf<E: Error>(self, v: Vec<u8>) -> Result<Vec<u8>, E> {
            Ok(v)
        }

        // Formats without a byte type (JSON, …) send a sequence of numbers.
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<u8>, A::Error> {
            // Capacity from the claimed length only up to a small cap; the rest grows as
            // elements actually arrive.
            let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(4096));
            while let Some(b) = seq.next_element()? {
                out.push(b);
            }
            Ok(out)
        }
    }
}

/// `#[serde(with = "crate::wire::string")]` for `String`: decoded from a borrowed `&str`.
pub mod string {
    use super::*;

    // serde's `with` calls this with `&String`.
    #[allow(clippy::ptr_arg)]
    pub fn serialize<S: Serializer>(v: &String, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(v)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<String, D::Error> {
        d.deserialize_str(StrVisitor)
    }

    struct StrVisitor;

    impl Visitor<'_> for StrVisitor {
        type Value = String;

        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("a string")
        }

        fn visit_str<E: Error>(self, v: &str) -> Result<String, E> {
            Ok(v.to_owned())
        }

        fn visit_string<E: Error>(self, v: String) -> Result<String, E> {
            Ok(v)
        }
    }
}
