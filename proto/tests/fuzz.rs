//! Property tests: arbitrary and corrupted bytes never panic the decoder, and whatever it accepts
//! is a message that round-trips.

mod common;

use std::fmt::Debug;
use std::sync::LazyLock;

use proptest::collection::vec;
use proptest::prelude::*;
use proto::{Message, decode, encode};

/// Decoding `bytes` must return; an `Ok` must survive a second encode → decode unchanged.
fn decode_is_total<M: Message + PartialEq + Debug>(bytes: &[u8]) -> Result<(), TestCaseError> {
    if let Ok(m) = decode::<M>(bytes) {
        let again = encode(&m).map_err(|e| TestCaseError::fail(format!("re-encode: {e}")))?;
        let back =
            decode::<M>(&again).map_err(|e| TestCaseError::fail(format!("re-decode: {e}")))?;
        prop_assert_eq!(back, m);
    }
    Ok(())
}

/// Valid frames of `M` to corrupt.
fn frames<M: Message>(samples: Vec<M>) -> Vec<Vec<u8>> {
    samples.iter().map(|m| encode(m).unwrap()).collect()
}

/// Applies `flips` (position as a fraction of the frame, xor mask) to a copy of `frame`.
fn corrupt(frame: &[u8], flips: &[(f64, u8)]) -> Vec<u8> {
    let mut out = frame.to_vec();
    for &(at, mask) in flips {
        let i = ((at * out.len() as f64) as usize).min(out.len() - 1);
        out[i] ^= mask;
    }
    out
}

macro_rules! fuzz_message {
    ($name:ident, $ty:ty, $samples:expr) => {
        mod $name {
            use super::*;

            static FRAMES: LazyLock<Vec<Vec<u8>>> = LazyLock::new(|| frames::<$ty>($samples));

            proptest! {
                #![proptest_config(ProptestConfig::with_cases(100_000))]

                #[test]
                fn random_bytes(bytes in vec(any::<u8>(), 0..512)) {
                    decode_is_total::<$ty>(&bytes)?;
                }

                #[test]
                fn random_body_behind_valid_header(body in vec(any::<u8>(), 0..512)) {
                    let mut frame = common::header::<$ty>();
                    frame.extend(body);
                    decode_is_total::<$ty>(&frame)?;
                }
            }

            proptest! {
                #![proptest_config(ProptestConfig::with_cases(25_000))]

                #[test]
                fn flipped_bytes_of_valid_frames(
                    pick in any::<prop::sample::Index>(),
                    flips in vec((0.0..1.0f64, 1..=255u8), 1..4),
                ) {
                    let frame = pick.get(&FRAMES);
                    decode_is_total::<$ty>(&corrupt(frame, &flips))?;
                }
            }
        }
    };
}

fuzz_message!(intent, proto::Intent, common::intents());
fuzz_message!(transition_chunk, proto::TransitionChunk, common::chunks());
fuzz_message!(weights, proto::Weights, common::weights());
fuzz_message!(episode_stats, proto::EpisodeStats, common::episodes());
fuzz_message!(status, proto::Status, common::statuses());
fuzz_message!(control, proto::Control, common::controls());
