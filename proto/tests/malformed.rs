//! Malformed frames are rejected with the right error, never a panic or a huge allocation.

mod common;

use std::fmt::Debug;
use std::time::{Duration, Instant};

use proto::{
    Control, EpisodeStats, HEADER_LEN, Intent, Message, ProtoError, Status, TransitionChunk,
    Weights, decode, encode,
};

fn prefixes_rejected<M: Message + Debug>(samples: &[M]) {
    for m in samples {
        let frame = encode(m).unwrap();
        for cut in 0..frame.len() {
            let res = decode::<M>(&frame[..cut]);
            assert!(
                res.is_err(),
                "{} decoded from {cut} of {} bytes",
                M::NAME,
                frame.len()
            );
        }
    }
}

#[test]
fn every_strict_prefix_is_rejected() {
    prefixes_rejected(&common::intents());
    prefixes_rejected(&common::chunks());
    prefixes_rejected(&common::weights());
    prefixes_rejected(&common::episodes());
    prefixes_rejected(&common::statuses());
    prefixes_rejected(&common::controls());
}

#[test]
fn short_header_is_truncated() {
    let frame = encode(&Control::Pause { learner: 5 }).unwrap();
    for cut in 0..HEADER_LEN {
        match decode::<Control>(&frame[..cut]) {
            Err(ProtoError::Truncated {
                kind: "Control",
                len,
                needed,
            }) => {
                assert_eq!((len, needed), (cut, HEADER_LEN));
            }
            other => panic!("cut {cut}: {other:?}"),
        }
    }
    let frame = encode(&common::weights()[0]).unwrap();
    assert!(matches!(
        decode::<Weights>(&frame[..frame.len() - 100]),
        Err(ProtoError::Truncated {
            kind: "Weights",
            ..
        })
    ));
}

/// A valid frame padded with zeros to `len` bytes.
fn padded<M: Message>(m: &M, len: usize) -> Vec<u8> {
    let mut frame = encode(m).unwrap();
    frame.resize(len, 0);
    frame
}

fn over_limit_is_too_large<M: Message + Debug>(m: &M) {
    // Without the size check this would be TrailingBytes: the limit is checked first.
    let res = decode::<M>(&padded(m, M::MAX_BYTES + 1));
    match res {
        Err(ProtoError::TooLarge { kind, len, limit }) => {
            assert_eq!(
                (kind, len, limit),
                (M::NAME, M::MAX_BYTES + 1, M::MAX_BYTES)
            );
        }
        other => panic!("{}: {other:?}", M::NAME),
    }
    // Garbage over the limit is rejected the same way, before the header is read.
    let garbage = vec![0xAB; M::MAX_BYTES + 1];
    assert!(
        matches!(decode::<M>(&garbage), Err(ProtoError::TooLarge { .. })),
        "{}",
        M::NAME
    );
    // At the limit the frame is decoded (and found to have trailing bytes).
    let res = decode::<M>(&padded(m, M::MAX_BYTES));
    assert!(
        matches!(res, Err(ProtoError::TrailingBytes { .. })),
        "{}: {res:?}",
        M::NAME
    );
}

#[test]
fn one_byte_over_the_limit_is_too_large() {
    over_limit_is_too_large(&common::intents()[0]);
    over_limit_is_too_large(&common::chunks()[0]);
    over_limit_is_too_large(&common::weights()[0]);
    over_limit_is_too_large(&common::episodes()[0]);
    over_limit_is_too_large(&common::statuses()[0]);
    over_limit_is_too_large(&Control::Pause { learner: 5 });
}

#[test]
fn wrong_version_is_rejected() {
    let current = proto::PROTOCOL_VERSION;
    for version in [0u16, current - 1, current + 1, u16::MAX] {
        let mut frame = encode(&common::chunks()[0]).unwrap();
        frame[2..4].copy_from_slice(&version.to_le_bytes());
        match decode::<TransitionChunk>(&frame) {
            Err(ProtoError::WrongVersion { got, expected }) => {
                assert_eq!((got, expected), (version, proto::PROTOCOL_VERSION));
            }
            other => panic!("{other:?}"),
        }
    }
}

#[test]
fn bad_magic_is_rejected() {
    let mut frame = encode(&Control::Resume { learner: 5 }).unwrap();
    frame[0] ^= 0xff;
    assert!(matches!(
        decode::<Control>(&frame),
        Err(ProtoError::BadMagic { .. })
    ));
    assert!(matches!(
        decode::<Status>(b"{\"json\": 1}"),
        Err(ProtoError::BadMagic { .. })
    ));
}

#[test]
fn wrong_kind_is_rejected() {
    let frame = encode(&common::weights()[0]).unwrap();
    match decode::<Intent>(&frame) {
        Err(ProtoError::WrongKind { got, expected }) => {
            assert_eq!((got, expected), (Weights::KIND, "Intent"));
        }
        other => panic!("{other:?}"),
    }
    let frame = encode(&Control::Pause { learner: 5 }).unwrap();
    assert!(matches!(
        decode::<Status>(&frame),
        Err(ProtoError::WrongKind { .. })
    ));
}

fn trailing_byte_is_rejected<M: Message + Debug>(m: &M) {
    let mut frame = encode(m).unwrap();
    frame.push(0);
    match decode::<M>(&frame) {
        Err(ProtoError::TrailingBytes { kind, extra }) => assert_eq!((kind, extra), (M::NAME, 1)),
        other => panic!("{}: {other:?}", M::NAME),
    }
}

#[test]
fn trailing_bytes_are_rejected() {
    trailing_byte_is_rejected(&common::intents()[0]);
    trailing_byte_is_rejected(&common::chunks()[0]);
    trailing_byte_is_rejected(&common::weights()[0]);
    trailing_byte_is_rejected(&common::episodes()[0]);
    trailing_byte_is_rejected(&common::statuses()[0]);
    trailing_byte_is_rejected(&Control::Stop {
        learner: 5,
        reason: "x".into(),
    });
}

/// `m` encodes, but decoding reports `Invalid` with `needle` in the reason.
fn rejected_as_invalid<M: Message + Debug>(m: &M, needle: &str) {
    let frame = encode(m).unwrap_or_else(|e| panic!("{} should encode: {e}", M::NAME));
    match decode::<M>(&frame) {
        Err(ProtoError::Invalid { kind, reason }) => {
            assert_eq!(kind, M::NAME);
            assert!(reason.contains(needle), "{needle:?} not in {reason:?}");
        }
        other => panic!("{} should be Invalid ({needle}): {other:?}", M::NAME),
    }
}

#[test]
fn shape_invalid_chunks_are_rejected() {
    let ok = common::chunk(4, 3);
    let mut m = ok.clone();
    m.actions.pop();
    rejected_as_invalid(&m, "actions");
    let mut m = ok.clone();
    m.obs.truncate(4 * 3 * 5); // forgot the bootstrap row
    rejected_as_invalid(&m, "obs");
    let mut m = ok.clone();
    m.listen.push(0);
    rejected_as_invalid(&m, "listen");
    let mut m = ok.clone();
    m.hidden.clear();
    rejected_as_invalid(&m, "hidden");
    let mut m = ok.clone();
    m.terminated.push(0);
    rejected_as_invalid(&m, "terminated");
    let mut m = ok.clone();
    m.actions[3] = 6;
    rejected_as_invalid(&m, "actions[3]");
    let mut m = ok.clone();
    m.alive[0] = 2;
    rejected_as_invalid(&m, "alive[0]");
    let mut m = ok.clone();
    m.heard[1] = 255;
    rejected_as_invalid(&m, "heard[1]");
    let mut m = ok.clone();
    m.truncated[0] = 7;
    rejected_as_invalid(&m, "truncated[0]");
    let mut m = ok.clone();
    m.rewards[2] = f32::NAN;
    rejected_as_invalid(&m, "rewards[2]");
    let mut m = ok.clone();
    m.obs[5] = f32::INFINITY;
    rejected_as_invalid(&m, "obs[5]");
    let mut m = ok.clone();
    m.n_actions = 33;
    rejected_as_invalid(&m, "n_actions");

    let mut empty = common::chunk(1, 1);
    empty.len = 0;
    empty.obs.truncate(5);
    empty.actions.clear();
    empty.rewards.clear();
    empty.alive.clear();
    empty.listen.clear();
    empty.heard.clear();
    empty.terminated.clear();
    empty.truncated.clear();
    rejected_as_invalid(&empty, "len");

    let mut m = ok;
    m.n_agents = 0;
    rejected_as_invalid(&m, "n_agents");
}

#[test]
fn shape_invalid_intents_are_rejected() {
    let ok = common::intent(3, 4);
    let mut m = ok.clone();
    m.greedy_actions[1] = 32;
    rejected_as_invalid(&m, "greedy_actions[1]");
    let mut m = ok.clone();
    m.rows.pop();
    rejected_as_invalid(&m, "rows");
    let mut m = ok.clone();
    m.present.push(true);
    rejected_as_invalid(&m, "present");
    let mut m = ok.clone();
    m.greedy_actions.clear();
    rejected_as_invalid(&m, "greedy_actions");
    let mut m = ok.clone();
    m.rows[0] = f32::NEG_INFINITY;
    rejected_as_invalid(&m, "rows[0]");
    let mut m = ok;
    (m.n_envs, m.present, m.rows, m.greedy_actions) = (0, vec![], vec![], vec![]);
    rejected_as_invalid(&m, "n_envs");
}

#[test]
fn other_invalid_messages_are_rejected() {
    let mut w = common::weights().remove(0);
    w.checksum ^= 1;
    rejected_as_invalid(&w, "checksum");
    let mut w = common::weights().remove(0);
    w.record[100] ^= 0x10;
    rejected_as_invalid(&w, "checksum");

    let mut e = common::episodes().remove(0);
    e.team_return = f32::NAN;
    rejected_as_invalid(&e, "team_return");
    let mut e = common::episodes().remove(0);
    e.agent_returns.clear();
    rejected_as_invalid(&e, "agent_returns");

    let mut s = common::statuses().remove(0);
    s.last_return = Some(f32::INFINITY);
    rejected_as_invalid(&s, "last_return");
    let mut s = common::statuses().remove(0);
    s.lag_mean = f32::NAN;
    rejected_as_invalid(&s, "lag_mean");
}

/// A frame of `M` whose body is a valid scalar `prefix` of `M`, then a length prefix claiming
/// `claim` elements for the next field, then a few bytes.
fn hostile<M: Message>(prefix: impl serde::Serialize, claim: u64) -> Vec<u8> {
    let cfg = bincode::config::standard();
    let mut frame = common::header::<M>();
    frame.extend(bincode::serde::encode_to_vec(prefix, cfg).unwrap());
    frame.extend(bincode::serde::encode_to_vec(claim, cfg).unwrap());
    frame.extend([1u8; 16]);
    frame
}

/// The claim is what fails (the frame ends, or bincode's limit trips, inside the field), and
/// fast.
fn claim_rejected_fast<M: Message + Debug>(what: &str, prefix: impl serde::Serialize, claim: u64) {
    let frame = hostile::<M>(prefix, claim);
    let start = Instant::now();
    let res = decode::<M>(&frame);
    let took = start.elapsed();
    assert!(
        matches!(
            res,
            Err(ProtoError::Truncated { .. })
                | Err(ProtoError::Decode {
                    source: bincode::error::DecodeError::LimitExceeded,
                    ..
                })
        ),
        "{what} claiming {claim}: {res:?}"
    );
    assert!(
        took < Duration::from_millis(50),
        "{what} claiming {claim} took {took:?}"
    );
}

#[test]
fn huge_length_prefix_fails_fast() {
    let chunk_scalars = (
        1u32, 2u64, 3u64, 4u64, 5u32, 6u64, 7u32, 3u16, 5u16, 6u16, 4u16, 8u32, 2u16,
    );
    for claim in [1u64 << 20, 1 << 28, 1 << 31, 1 << 40, u64::MAX] {
        let intent_scalars = (1u32, 2u16, 3u64, 4u64, 5u64, 6u16, 7u16);
        claim_rejected_fast::<Intent>("Intent.present", intent_scalars, claim);
        claim_rejected_fast::<TransitionChunk>("TransitionChunk.obs", chunk_scalars, claim);
        claim_rejected_fast::<TransitionChunk>(
            "TransitionChunk.actions",
            (chunk_scalars, vec![0.5f32; 60]),
            claim,
        );
        claim_rejected_fast::<Weights>("Weights.record", (1u64, 9u64, 2u64, 3u64), claim);
        let stats_scalars = (1u32, 2u64, 3u64, 4u32, 5u64, 6u32, 1.5f32);
        claim_rejected_fast::<EpisodeStats>("EpisodeStats.agent_returns", stats_scalars, claim);
        claim_rejected_fast::<Control>("Control.Stop.reason", (0u8, 9u64), claim);
    }
}
