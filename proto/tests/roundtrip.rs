//! Every message survives encode → decode unchanged; the frame layout is what the docs say.

mod common;

use proto::{
    Control, EpisodeStats, HEADER_LEN, Intent, Message, ProtoError, Status, TransitionChunk,
    Weights, decode, encode, peek_header,
};

#[test]
fn every_sample_round_trips() {
    common::intents()
        .iter()
        .for_each(common::assert_round_trips);
    common::chunks().iter().for_each(common::assert_round_trips);
    common::weights()
        .iter()
        .for_each(common::assert_round_trips);
    common::episodes()
        .iter()
        .for_each(common::assert_round_trips);
    common::statuses()
        .iter()
        .for_each(common::assert_round_trips);
    common::controls()
        .iter()
        .for_each(common::assert_round_trips);
}

#[test]
fn extreme_scalars_round_trip() {
    let mut chunk = common::chunk(2, 2);
    (chunk.actor, chunk.epoch, chunk.seq, chunk.policy_version) = (u32::MAX, u64::MAX, u64::MAX, 0);
    chunk.obs[0] = f32::MAX;
    chunk.obs[1] = f32::MIN_POSITIVE;
    chunk.rewards[0] = -0.0;
    common::assert_round_trips(&chunk);

    let mut intent = common::intent(2, 2);
    intent.present = vec![false, false];
    intent.greedy_actions = vec![31, 0];
    common::assert_round_trips(&intent);

    let weights = Weights::new(u64::MAX, u64::MAX, u64::MAX, vec![0xff; 70_000]);
    common::assert_round_trips(&weights);

    let stop = Control::Stop {
        learner: u64::MAX,
        reason: "ünïcödé ✓ — stop".to_owned(),
    };
    common::assert_round_trips(&stop);
}

#[test]
fn header_carries_version_and_kind() {
    fn check<M: Message>(m: &M) {
        let frame = encode(m).unwrap();
        assert_eq!(
            peek_header(&frame).unwrap(),
            (proto::PROTOCOL_VERSION, M::KIND),
            "{}",
            M::NAME
        );
    }
    check(&common::intents()[0]);
    check(&common::chunks()[0]);
    check(&common::weights()[0]);
    check(&common::episodes()[0]);
    check(&common::statuses()[0]);
    check(&Control::Pause { learner: 1 });
}

#[test]
fn weights_record_is_one_byte_block() {
    let record: Vec<u8> = (0..100_000u32).map(|i| (i % 253) as u8).collect();
    let frame = encode(&Weights::new(1, 2, 3, record.clone())).unwrap();
    // Header, four one-byte varints (version, learner, updates, env steps), a 5-byte length
    // prefix, the record, a 9-byte checksum.
    assert_eq!(frame.len(), HEADER_LEN + 4 + 5 + record.len() + 9);
    assert_eq!(&frame[HEADER_LEN + 4 + 5..frame.len() - 9], &record[..]);
}

#[test]
fn encode_refuses_frames_over_the_limit() {
    let mut stats = common::episodes().remove(0);
    stats.agent_returns = vec![1.0; EpisodeStats::MAX_BYTES / 4];
    match encode(&stats) {
        Err(ProtoError::TooLarge {
            kind: "EpisodeStats",
            len,
            limit,
        }) => {
            assert!(len > limit);
            assert_eq!(limit, EpisodeStats::MAX_BYTES);
        }
        other => panic!("expected TooLarge, got {other:?}"),
    }
}

#[test]
fn frames_up_to_the_limit_decode() {
    // A TransitionChunk close to its 16 MiB limit: 64 steps of 8 agents with 8000-float obs.
    let mut chunk = common::chunk(64, 8);
    chunk.obs_dim = 8000;
    chunk.obs = common::floats(65 * 8 * 8000, 9);
    let frame = encode(&chunk).unwrap();
    assert!(
        frame.len() > TransitionChunk::MAX_BYTES / 2,
        "{}",
        frame.len()
    );
    assert_eq!(decode::<TransitionChunk>(&frame).unwrap(), chunk);
}

#[test]
fn limits_are_as_specified() {
    const MIB: usize = 1 << 20;
    assert_eq!(Weights::MAX_BYTES, 256 * MIB);
    assert_eq!(TransitionChunk::MAX_BYTES, 16 * MIB);
    assert_eq!(Intent::MAX_BYTES, 4 * MIB);
    assert_eq!(EpisodeStats::MAX_BYTES, MIB);
    assert_eq!(Status::MAX_BYTES, 64 * 1024);
    assert_eq!(Control::MAX_BYTES, 64 * 1024);
}
