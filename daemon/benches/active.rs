//! Cost of one `ActiveDecoder::update` (issue 4, item 6): 82 active markers (the two-performers
//! stage's count) on 82 live tracks, each seen in the frames its code lights it (the default code
//! book: constant-weight words of 18 frames), with 2 % of its lit frames lost at random (occlusion)
//! and, every 6 s, one marker hidden for 10 frames and back on a new track (a re-decode).
//!
//! Run: `cargo bench -p mocapd --bench active`. Figures go to BENCHMARKS.md.
#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use criterion::{criterion_group, criterion_main, Criterion};
use mocap_engine::track::active::{ActiveDecoder, CodeBook, CodeBookParams, DecoderParams};

const MARKERS: u32 = 82;

/// One frame's input to the decoder.
struct FrameInput {
    live: Vec<u32>,
    seen: Vec<u32>,
}

/// `cycles` code cycles of input, deterministic (an LCG decides the lost frames).
fn frames(book: &CodeBook, cycles: u64) -> Vec<FrameInput> {
    let n = u64::from(book.length()) * cycles;
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let mut track_of: Vec<u32> = (0..MARKERS).collect();
    let mut next_track = MARKERS;
    let mut hidden_until = vec![0u64; MARKERS as usize];
    (0..n)
        .map(|seq| {
            if seq % 720 == 360 {
                let k = ((seq / 720) % u64::from(MARKERS)) as usize;
                hidden_until[k] = seq + 10;
                track_of[k] = next_track;
                next_track += 1;
            }
            let mut seen = Vec::new();
            for id in 0..MARKERS {
                state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
                let lost = (state >> 33) % 100 < 2;
                if book.lit(id, seq) == Some(true) && !lost && seq >= hidden_until[id as usize] {
                    seen.push(track_of[id as usize]);
                }
            }
            FrameInput { live: track_of.clone(), seen }
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let book = CodeBook::new(CodeBookParams::default()).unwrap();
    assert!(book.len() >= MARKERS as usize, "the default book has {} ids", book.len());
    let input = frames(&book, 100);
    let mut decoder = ActiveDecoder::new(book.clone(), DecoderParams::default()).unwrap();
    for (seq, f) in input.iter().enumerate() {
        decoder.update(seq as u64, &f.live, &f.seen, &[]);
    }
    let labelled = input.last().unwrap().live.iter().filter(|t| decoder.label(**t).is_some()).count();
    println!("after {} frames: {labelled} of {MARKERS} tracks labelled; {:?}", input.len(), decoder.stats());
    // A track that lost a lit frame is unseen for 2+ frames and re-verified over the next code
    // cycles (`reverify-gap-frames`), so at any frame some labels are suspended (68 of 82 measured).
    assert!(labelled * 4 >= 3 * MARKERS as usize, "the decoder labels the tracks: {labelled}");
    let mut k = 0usize;
    let mut seq = input.len() as u64;
    c.bench_function("active_decoder_update_82_markers", |b| {
        b.iter(|| {
            // The input repeats every `input.len()` frames, a whole number of code cycles, so the
            // codes stay in phase; the tracks renewed in it are renewed again (a new decode each).
            let f = &input[k];
            decoder.update(seq, &f.live, &f.seen, &[]);
            k = (k + 1) % input.len();
            seq += 1;
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
