//! Issue 4's accuracy acceptance, "8 cameras, 60 markers, 0.3 px noise: 3D RMS error <= 0.3 mm",
//! through the real daemon, against the simulator's truth and against the Cramer-Rao bound.
//!
//! How small a 3D error can be is the stage's geometry, not the software: a ray's error is the
//! pixel noise times range / focal length. So the test first computes the bound for the default
//! stage (1280 x 1024 sensors, f = 1150 px, a 4 m ring): with 0.3 px it is 0.82 mm (asserted above
//! 0.6 mm), so no unbiased estimator can meet the target there. It then runs a stage of the
//! cameras such a target is written for: 2432 x 2048 sensors with 3.45 um pixels (the Vicon Vantage 5
//! class) behind 12.5 mm lenses, so f = 12.5 / 0.00345 = 3623 px, on the same 4 m ring, 8 cameras,
//! the crossing-hands performer (41 markers) with the three rigid props (14 more: 55 markers),
//! 0.3 px radial RMS centroid noise and 0.5 reflections per camera frame. (55 markers, not 60: the
//! simulator has three props; the error per point does not depend on the count.)
//!
//! Bounds (each frame's nearest point within 5 mm of each true marker):
//! - 3D RMS error <= 0.3 mm, the figure. Measured 0.259 mm (the default stage's bound: 0.822).
//! - The points whose rays all come from their marker's own blobs (99 % of them): RMS <= 1.05 x the
//!   Cramer-Rao bound of their own camera sets (computed from the projection Jacobians at the true
//!   marker, with the simulator's per-axis sigma of 0.3 / sqrt(2) px). Measured 0.248 mm against
//!   0.248 mm: correspondence, triangulation and Gauss-Newton refinement are as good as any unbiased
//!   estimator can be with those rays. ~39 000 points pin the RMS to ~0.4 %; the margin is for the
//!   noise clamp and rays shed as outliers.
//! - The others, which took a merged blob (two markers' images run together, biased towards the
//!   other) or a reflection in some camera, <= 1.5 % of the points: measured 0.78 %, RMS 0.87 mm.
//!   Their error is the blob's bias, which within the reprojection gate no test on one point can
//!   tell from noise.
//! - At least 99 % of the (marker, frame) pairs seen by 2+ cameras reconstructed (measured all);
//!   duplicates (a second point within 5 mm of a marker) <= 0.1 % (measured 20 of 39 423).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use mocap_engine::camera::jacobian::project_with_jacobian;
use mocap_engine::camera::CameraModel;
use mocap_sim::{Stage, StageConfig};
use mocapd::take::TakeContents;
use nalgebra::{Matrix3, Point3};

const NOISE_PX: f64 = 0.3;

/// Trace of the Cramer-Rao covariance (expected squared 3D error, m^2) of a point at `p` seen by the
/// cameras in `mask`, with isotropic per-axis pixel noise `sigma_px`.
fn cramer_rao_m2(cams: &[CameraModel], mask: u64, p: &Point3<f64>, sigma_px: f64) -> f64 {
    let mut info = Matrix3::zeros();
    for (_, cam) in cams.iter().enumerate().filter(|(c, _)| mask & (1 << c) != 0) {
        if let Some(j) = project_with_jacobian(&cam.intrinsics, &cam.distortion, &cam.camera_from_world.0, p) {
            info += j.d_point.transpose() * j.d_point;
        }
    }
    info.try_inverse().map_or(f64::INFINITY, |cov| cov.trace() * sigma_px * sigma_px)
}

/// The bound's RMS (m) over 4 s of a stage's truth, each marker with every camera that saw it.
fn stage_bound_rms(cfg: StageConfig) -> f64 {
    let stage = Stage::new(cfg).unwrap();
    let (mut sum, mut n) = (0.0, 0usize);
    for tick in (0..480).step_by(4) {
        let truth = stage.truth(tick);
        for (m, p) in truth.markers.iter().enumerate() {
            if truth.seen_by[m].count_ones() >= 2 {
                sum += cramer_rao_m2(stage.cameras(), truth.seen_by[m], p, NOISE_PX / 2f64.sqrt());
                n += 1;
            }
        }
    }
    (sum / n as f64).sqrt()
}

#[test]
fn eight_cameras_reach_a_third_of_a_millimetre_within_10_percent_of_the_bound() {
    let default_stage: StageConfig =
        toml::from_str("scenario = \"crossing-hands\"\ncameras = 8\nnoise-px = 0.3\n").unwrap();
    let default_bound = stage_bound_rms(default_stage);
    println!("default stage: Cramer-Rao RMS {:.3} mm", default_bound * 1e3);
    assert!(default_bound > 0.6e-3, "the default stage's bound is {:.3} mm", default_bound * 1e3);

    let sim = "seed = 4\nscenario = \"crossing-hands\"\ncameras = 8\nnoise-px = 0.3\nwidth = 2432\nheight = 2048\n\
               focal-px = 3623.0\nrigid-props = 3\nfalse-blobs-per-frame = 0.5\n";
    let stage = Stage::new(toml::from_str(sim).unwrap()).unwrap();
    let cams = stage.cameras().to_vec();
    let dir = tempfile::tempdir().unwrap();
    let config = format!("[stage]\nkind = \"sim\"\n\n[sim]\n{sim}");
    let take = TakeContents::read(&mocap_tests::record_take(dir.path(), "v5", &config, "6")).unwrap();
    assert!(take.frames.len() > 600, "{} frames", take.frames.len());

    // Per frame, each marker's nearest point within 5 mm; a point whose rays include a blob that is
    // not the marker's own (a merged blob or a reflection: a camera outside the truth's `seen_by`)
    // is counted apart, since its error is that blob's bias, which no bound on the noise covers.
    let sigma = NOISE_PX / 2f64.sqrt();
    let (mut clean, mut clean_sq, mut clean_crb) = (0usize, 0.0, 0.0);
    let (mut foreign, mut foreign_sq, mut all_sq, mut matched, mut seen2, mut duplicates) =
        (0usize, 0.0, 0.0, 0usize, 0usize, 0usize);
    let mut found2 = 0usize;
    for f in &take.frames {
        let truth = stage.truth(f.tick);
        seen2 += truth.seen_by.iter().filter(|m| m.count_ones() >= 2).count();
        let mut best: Vec<Option<(f64, u64)>> = vec![None; truth.markers.len()];
        for p in &f.points {
            let pos = Point3::from(p.position_m);
            let (m, d) = truth
                .markers
                .iter()
                .enumerate()
                .map(|(m, t)| (m, (t - pos).norm()))
                .fold((0, f64::INFINITY), |b, x| if x.1 < b.1 { x } else { b });
            if d < 0.005 {
                if best[m].is_some() {
                    duplicates += 1;
                }
                if best[m].is_none_or(|(bd, _)| d < bd) {
                    best[m] = Some((d, p.camera_mask));
                }
            }
        }
        for (m, b) in best.iter().enumerate() {
            let Some((d, mask)) = *b else { continue };
            matched += 1;
            found2 += usize::from(truth.seen_by[m].count_ones() >= 2);
            all_sq += d * d;
            if mask & !truth.seen_by[m] == 0 {
                clean += 1;
                clean_sq += d * d;
                clean_crb += cramer_rao_m2(&cams, mask, &truth.markers[m], sigma);
            } else {
                foreign += 1;
                foreign_sq += d * d;
            }
        }
    }
    let rms = (all_sq / matched as f64).sqrt();
    let clean_rms = (clean_sq / clean as f64).sqrt();
    let bound = (clean_crb / clean as f64).sqrt();
    let recall = found2 as f64 / seen2 as f64;
    println!(
        "Vantage-5-class stage: {found2} of the {seen2} markers seen by 2+ cameras reconstructed ({:.2} %; {matched} in all), \
         {duplicates} duplicates; RMS {:.3} mm; {clean} points from their own blobs: RMS {:.3} mm, \
         Cramer-Rao {:.3} mm (ratio {:.3}); {foreign} with a merged blob or reflection: RMS {:.3} mm; \
         the stage's bound with every camera that saw each marker {:.3} mm",
        100.0 * recall,
        rms * 1e3,
        clean_rms * 1e3,
        bound * 1e3,
        clean_rms / bound,
        (foreign_sq / foreign.max(1) as f64).sqrt() * 1e3,
        stage_bound_rms(toml::from_str(sim).unwrap()) * 1e3
    );
    assert!(recall >= 0.99, "recall {recall}");
    assert!(duplicates as f64 <= 0.001 * matched as f64, "{duplicates} duplicate points");
    assert!(rms <= 0.3e-3, "3D RMS {:.3} mm", rms * 1e3);
    assert!(clean_rms <= 1.05 * bound, "3D RMS {:.3} mm against the bound {:.3} mm", clean_rms * 1e3, bound * 1e3);
    assert!(foreign as f64 <= 0.015 * matched as f64, "{foreign} points with a foreign blob");
}
