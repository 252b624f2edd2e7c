//! Decoding hostile frames allocates about the frame's size at most, whatever their length
//! prefixes claim.
//!
//! Its own test binary with a single test, because it swaps in a counting global allocator and
//! measures the peak of live heap bytes.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};

use proto::{Control, EpisodeStats, Intent, Message, TransitionChunk, Weights, decode, encode};

struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to `System`, only counting sizes.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let live = LIVE.fetch_add(layout.size(), Relaxed) + layout.size();
        PEAK.fetch_max(live, Relaxed);
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size(), Relaxed);
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let live = LIVE.fetch_add(layout.size(), Relaxed) + layout.size();
        PEAK.fetch_max(live, Relaxed);
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // Old and new block are both live while the data is copied.
        let live = LIVE.fetch_add(new_size, Relaxed) + new_size;
        PEAK.fetch_max(live, Relaxed);
        let out = unsafe { System.realloc(ptr, layout, new_size) };
        LIVE.fetch_sub(layout.size(), Relaxed);
        out
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Peak extra heap bytes while decoding `frame` as `M`, and whether it decoded.
fn peak_decode<M: Message>(frame: &[u8]) -> (usize, bool) {
    let base = LIVE.load(Relaxed);
    PEAK.store(base, Relaxed);
    let ok = decode::<M>(frame).is_ok();
    (PEAK.load(Relaxed) - base, ok)
}

/// serde pre-allocates at most 1 MiB for a sequence whatever its claimed length.
const SERDE_PREALLOC: usize = 1 << 20;
const SLACK: usize = 64 << 10;

fn varint(n: u64) -> Vec<u8> {
    bincode::serde::encode_to_vec(n, bincode::config::standard()).unwrap()
}

fn hostile<M: Message>(prefix: impl serde::Serialize, claim: u64) -> Vec<u8> {
    let mut frame = common::header::<M>();
    frame.extend(bincode::serde::encode_to_vec(prefix, bincode::config::standard()).unwrap());
    frame.extend(varint(claim));
    frame.extend([1u8; 64]);
    frame
}

fn check_hostile<M: Message>(what: &str, frame: &[u8]) {
    let (peak, ok) = peak_decode::<M>(frame);
    assert!(!ok, "{what} decoded");
    let bound = frame.len() + SERDE_PREALLOC + SLACK;
    assert!(
        peak <= bound,
        "{what}: {peak} bytes allocated for a {}-byte frame",
        frame.len()
    );
}

#[test]
fn decode_allocation_is_bounded_by_the_input() {
    let chunk_scalars = (
        1u32, 2u64, 3u64, 4u64, 5u32, 6u64, 7u32, 3u16, 5u16, 6u16, 4u16, 8u32, 2u16,
    );
    for shift in [10u32, 16, 20, 24, 27, 28, 29, 30, 32, 40] {
        let claim = 1u64 << shift;
        let what = |field: &str| format!("{field} claiming 2^{shift}");
        check_hostile::<Intent>(
            &what("Intent.present"),
            &hostile::<Intent>((1u32, 2u16, 3u64, 4u64, 5u64, 6u16, 7u16), claim),
        );
        check_hostile::<TransitionChunk>(
            &what("TransitionChunk.obs"),
            &hostile::<TransitionChunk>(chunk_scalars, claim),
        );
        check_hostile::<Weights>(
            &what("Weights.record"),
            &hostile::<Weights>((1u64, 2u64, 3u64), claim),
        );
        check_hostile::<EpisodeStats>(
            &what("EpisodeStats.agent_returns"),
            &hostile::<EpisodeStats>((1u32, 2u64, 3u64, 4u32, 5u64, 6u32, 1.5f32), claim),
        );
        check_hostile::<Control>(&what("Control.reason"), &hostile::<Control>(0u8, claim));

        // A byte field after a valid float field: `actions` claims the huge length.
        check_hostile::<TransitionChunk>(
            &what("TransitionChunk.actions"),
            &hostile::<TransitionChunk>((chunk_scalars, vec![0.5f32; 60]), claim),
        );
    }

    // A valid frame decodes into about its own size.
    let big = Weights::new(1, 2, 3, vec![5; 8 << 20]);
    let frame = encode(&big).unwrap();
    let (peak, ok) = peak_decode::<Weights>(&frame);
    assert!(ok);
    assert!(peak <= frame.len() + SLACK, "{peak} for {}", frame.len());
}
