//! 2D detection cost (issue 4's target: under 2 ms a frame): a 1280 x 1024 8-bit frame with 40
//! Gaussian markers (3-12 px across) on a noisy background, fixed threshold and adaptive threshold.
//! Run: `cargo bench -p mocapd --bench detect`; it leaves the frame in target/bench-detect-frame.pgm for
//! bench/opencv_detect.py. Figures go to BENCHMARKS.md.
#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use criterion::{criterion_group, criterion_main, Criterion};
use mocap_engine::detect::{detect, DetectParams, Threshold};
use mocap_engine::image::GrayImage;

fn frame() -> GrayImage {
    let (w, h) = (1280usize, 1024usize);
    let mut state = 0x1234_5678_9abc_def0u64;
    let mut next = move || {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut f = vec![0f64; w * h];
    for v in f.iter_mut() {
        *v = 12.0 + 6.0 * next();
    }
    for _ in 0..40 {
        let (cx, cy) = (20.0 + next() * (w as f64 - 40.0), 20.0 + next() * (h as f64 - 40.0));
        let sigma = 0.75 + next() * 2.25; // 4 sigma = 3..12 px
        let r = (4.0 * sigma).ceil() as i64 + 1;
        for y in (cy as i64 - r)..=(cy as i64 + r) {
            for x in (cx as i64 - r)..=(cx as i64 + r) {
                let d2 = (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2);
                f[y as usize * w + x as usize] += 220.0 * (-d2 / (2.0 * sigma * sigma)).exp();
            }
        }
    }
    GrayImage { width: w, height: h, data: f.iter().map(|v| v.round().clamp(0.0, 255.0) as u8).collect() }
}

fn bench(c: &mut Criterion) {
    let img = frame();
    // The same frame for bench/opencv_detect.py (OpenCV's threshold + connectedComponentsWithStats).
    let pgm = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/bench-detect-frame.pgm");
    let mut bytes = format!("P5\n{} {}\n255\n", img.width, img.height).into_bytes();
    bytes.extend_from_slice(&img.data);
    if let Err(e) = std::fs::write(&pgm, bytes) {
        eprintln!("cannot write {}: {e}", pgm.display());
    }
    let fixed = DetectParams { threshold: Threshold::Fixed(64), ..DetectParams::default() };
    let found = detect(&img, &fixed, None, None).unwrap().len();
    assert!((36..=40).contains(&found), "{found} blobs (some of the 40 may touch)");
    c.bench_function("detect_1280x1024_40_markers_fixed", |b| b.iter(|| detect(&img, &fixed, None, None).unwrap()));
    let adaptive =
        DetectParams { threshold: Threshold::Adaptive { window: 31, offset: 40 }, ..DetectParams::default() };
    c.bench_function("detect_1280x1024_40_markers_adaptive", |b| {
        b.iter(|| detect(&img, &adaptive, None, None).unwrap())
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
