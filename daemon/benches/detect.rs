//! 2D detection cost (issue 4's target: at least 1 Gpx/s on one core, 5x OpenCV): a 1280 x 1024
//! 8-bit frame with 60 Gaussian markers (3-12 px across, one in each cell of a 10 x 6 grid, placed at
//! random in it) on a noisy background, fixed threshold and adaptive threshold.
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
    // Cells of 128 x 170 px; a marker's centre keeps 16 px from its cell's edges, so none touch.
    for cell in 0..60 {
        let (gx, gy) = ((cell % 10) as f64 * 128.0, (cell / 10) as f64 * (h as f64 / 6.0));
        let (cx, cy) = (gx + 16.0 + next() * 96.0, gy + 16.0 + next() * (h as f64 / 6.0 - 32.0));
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
    assert_eq!(found, 60, "{found} blobs of 60 markers");
    c.bench_function("detect_1280x1024_60_markers_fixed", |b| b.iter(|| detect(&img, &fixed, None, None).unwrap()));
    let adaptive =
        DetectParams { threshold: Threshold::Adaptive { window: 31, offset: 40 }, ..DetectParams::default() };
    c.bench_function("detect_1280x1024_60_markers_adaptive", |b| {
        b.iter(|| detect(&img, &adaptive, None, None).unwrap())
    });
}

/// The simulator's image cameras (`mocap_sim::image`): rendering one 1280 x 1024 8-bit frame of 60
/// markers 3-12 px across (default noise and three reflections), and rendering plus detecting it (what
/// one image-mode camera thread does per frame).
fn bench_sim_images(c: &mut Criterion) {
    use mocap_sim::image::{markers_at_pixels, CameraOutput, ImageRenderer};
    let cfg = mocap_sim::StageConfig { camera_output: CameraOutput::Images, ..mocap_sim::StageConfig::default() };
    let cam = mocap_sim::camera::ring_cameras(&cfg).remove(0);
    // 60 markers on a 10 x 6 grid of 128 x 170 px cells, diameters 3 .. 12 px.
    let spots: Vec<(f64, f64, f64)> = (0..60)
        .map(|i| {
            let (cx, cy) = ((i % 10) as f64 * 128.0 + 64.3, (i / 10) as f64 * 170.0 + 85.7);
            (cx, cy, 3.0 + 9.0 * i as f64 / 59.0)
        })
        .collect();
    let scene = markers_at_pixels(&cam, &spots, cfg.marker_radius_m);
    let mut renderer = ImageRenderer::new(&cfg, 0, &cam);
    let fixed = DetectParams { threshold: Threshold::Fixed(64), ..DetectParams::default() };
    let img = renderer.render(0, &scene, None).gray8().unwrap();
    let found = detect(&img, &fixed, None, None).unwrap().len();
    assert!((60..=63).contains(&found), "{found} blobs: 60 markers and up to 3 reflections");
    let mut tick = 0u64;
    c.bench_function("sim_render_image_1280x1024_60_markers", |b| {
        b.iter(|| {
            tick += 1;
            renderer.render(tick, &scene, None)
        })
    });
    c.bench_function("sim_render_and_detect_1280x1024_60_markers", |b| {
        b.iter(|| {
            tick += 1;
            let img = renderer.render(tick, &scene, None).gray8().unwrap();
            detect(&img, &fixed, None, None).unwrap()
        })
    });
}

criterion_group!(benches, bench, bench_sim_images);
criterion_main!(benches);
