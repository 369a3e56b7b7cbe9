//! Calibration cost: the 8-camera wand bundle adjustment of `mocap calibrate wand` (issue 3's target:
//! under 5 s) on 2000 simulated wand frames with 0.3 px noise, from nominal lenses; checkerboard
//! calibration of OpenCV's 13 left sample images (solve alone, and detection + solve).
//! Run: `cargo bench -p mocapd --bench calibration`. Figures go to BENCHMARKS.md.
#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use criterion::{criterion_group, criterion_main, Criterion};
use mocap_engine::calib::wand::{identify_wand, solve_wand, WandFrame, WandOptions};
use mocap_engine::camera::{CameraFromWorld, CameraModel, Distortion, Intrinsics};
use mocap_sim::{Scenario, Stage, StageConfig};
use nalgebra::{Isometry3, Point2};

fn wand_frames(stage: &Stage, ticks: u64) -> Vec<WandFrame> {
    (0..ticks)
        .map(|tick| WandFrame {
            tick,
            views: (0..stage.cameras().len())
                .map(|c| {
                    let blobs: Vec<Point2<f64>> =
                        stage.render(c, tick).centroids.iter().map(|b| Point2::new(b.x, b.y)).collect();
                    identify_wand(&blobs, WandOptions::default().collinearity_px)
                })
                .collect(),
        })
        .filter(|f| f.views.iter().filter(|v| v.is_some()).count() >= 2)
        .collect()
}

fn nominal(stage: &Stage) -> Vec<CameraModel> {
    stage
        .cameras()
        .iter()
        .map(|c| CameraModel {
            intrinsics: Intrinsics { fx: 1150.0, fy: 1150.0, cx: 639.5, cy: 511.5, skew: 0.0 },
            distortion: Distortion::default(),
            camera_from_world: CameraFromWorld(Isometry3::identity()),
            ..c.clone()
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let cfg = StageConfig { seed: 7, rate_hz: 240.0, scenario: Scenario::Wand, ..StageConfig::default() };
    let stage = Stage::new(cfg).unwrap();
    let frames = wand_frames(&stage, 2000);
    let start = nominal(&stage);
    let opts = WandOptions::default();
    let bundle = mocapd::calibrate::wand_bundle_options();
    let mut g = c.benchmark_group("calibration");
    g.sample_size(10);
    g.bench_function("wand_8cam_2000frames_init_and_bundle", |b| {
        b.iter(|| solve_wand(&start, &frames, &opts, &bundle, 3000, &mut |_| {}).unwrap())
    });
    // Board calibration of OpenCV's 13 left images (9x6, 25 mm): the solve alone on the detected corners
    // (what bench/opencv_board.py times OpenCV's calibrateCamera on), and detection + solve.
    if let Some(data) = mocap_engine::formats::reference_data_dir() {
        use mocap_engine::calib::board::BoardOptions;
        use mocap_engine::calib::zhang::{calibrate_board, observe_with, ZhangOptions};
        let dir = data.join("calib/opencv_samples_data");
        let images: Vec<mocap_engine::image::GrayImage> = [1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14]
            .iter()
            .map(|k| {
                mocap_engine::image::GrayImage::decode(&std::fs::read(dir.join(format!("left{k:02}.jpg"))).unwrap())
                    .unwrap()
            })
            .collect();
        let opts = BoardOptions::opencv_tutorial();
        let views: Vec<_> = images.iter().map(|i| observe_with(i, (9, 6), &opts)).collect();
        g.bench_function("board_solve_13_left_views", |b| {
            b.iter(|| calibrate_board(&views, (9, 6), 0.025, &ZhangOptions::default()).unwrap())
        });
        g.bench_function("board_detect_and_solve_13_left_images", |b| {
            b.iter(|| {
                let v: Vec<_> = images.iter().map(|i| observe_with(i, (9, 6), &opts)).collect();
                calibrate_board(&v, (9, 6), 0.025, &ZhangOptions::default()).unwrap()
            })
        });
    } else {
        eprintln!("reference data not found: skipping the board benchmarks");
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
