//! The camera ring and centroid rendering.
//!
//! # Ring
//!
//! `cameras` cameras stand evenly spaced in azimuth on a circle of radius `ring-radius-m` around the
//! world origin (camera `i` at azimuth `2 pi i / N` from +x, counter-clockwise), at heights alternating
//! [`LOW_HEIGHT_M`] (even `i`) and [`HIGH_HEIGHT_M`] (odd `i`), each looking at [`LOOK_AT`] with world +z
//! up in the image. Intrinsics: `fx = fy = focal_px`, principal point at the sensor centre
//! (`(w - 1) / 2, (h - 1) / 2` in the pixel-centre convention) moved by up to +-3 px, lens distortion
//! the configured coefficients scaled by `1 + 0.1 u` with `u` uniform in [-1, 1] per coefficient. The
//! per-camera deviations are drawn from the seed, so the ground-truth calibration is a pure function
//! of the configuration.
//!
//! # Rendering
//!
//! [`render`] is a pure function of (configuration, camera, tick, scene): its random numbers come from a
//! generator seeded with [`frame_seed`]`(seed, camera, tick)`, so anyone holding the configuration can
//! recompute exactly what a camera emitted. In order:
//!
//! 1. One uniform draw: below `drop_probability` the frame is lost ([`SimCameraFrame::dropped`]).
//! 2. For every marker, in marker order, two standard-normal draws (x, y noise) are taken whether the
//!    marker is visible or not, so one marker's noise does not depend on the others' visibility. The
//!    marker is projected with the full camera model (distortion included); it is skipped when behind
//!    the camera, when its image disc (plus a 1 px margin) leaves the sensor, or when occluded: the
//!    segment from the camera centre to the marker centre, shortened by one marker radius at the marker
//!    end, passes within a capsule's radius of its axis (1 um tolerance). Shortening by the marker
//!    radius keeps a marker from being hidden by the capsule it rests on when seen from its own side
//!    (the shortened segment ends no closer to it than the marker's base,
//!    [`crate::performer::MARKER_BASE_M`]), while a marker on the far side of its limb is still
//!    hidden: the ray has to cross the limb to reach it. Near the silhouette the marker's sphere sticks
//!    out past the limb and is seen, as a real marker is.
//! 3. Visible markers whose image discs come within [`MERGE_GAP_PX`] of each other merge into one blob,
//!    as their thresholded images would in a real camera (transitively: a chain of touching discs is one
//!    blob). The merged blob's centroid is the area-weighted mean of its members' noisy centroids, its
//!    area their sum, and its truth `None`: it is an observation of no single marker at the accuracy the
//!    noise model promises, and counting it would bias accuracy figures by up to a few pixels.
//!    The merge test uses the exact projections, so noise never splits or joins blobs.
//! 4. Each surviving marker blob gets its noise: `x += s * n_x`, `y += s * n_y` with `s = noise_px / sqrt(2)`
//!    (so `noise_px` is the radial RMS centroid error), clamped
//!    to the sensor; area `pi r^2` with `r = fx * marker_radius / depth` pixels, at least 1 px.
//! 5. A Poisson(`false_blobs_per_frame`) number of reflections at uniformly random pixels with areas
//!    uniform in 1..4 px and truth `None` (they never merge with markers).
//! 6. The blob list is shuffled (Fisher-Yates from the same generator): consumers must not rely on order.

use mocap_drivers::Centroid;
use mocap_engine::camera::{CameraFromWorld, CameraModel, Distortion, Intrinsics};
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Poisson, StandardNormal};
use rand_pcg::Pcg64Mcg;

use crate::config::StageConfig;
use crate::performer::{point_segment_distance_sq, segment_segment_distance_sq, WorldCapsule};

/// Height of the even-numbered cameras, m.
pub const LOW_HEIGHT_M: f64 = 2.3;
/// Height of the odd-numbered cameras, m.
pub const HIGH_HEIGHT_M: f64 = 2.7;
/// The point every camera looks at (world, m).
pub const LOOK_AT: [f64; 3] = [0.0, 0.0, 0.9];
/// Image discs closer than this (edge to edge, pixels) merge into one blob.
pub const MERGE_GAP_PX: f64 = 1.5;
/// Occlusion tolerance: a ray must pass this far inside a capsule's radius to count as blocked, m.
pub const OCCLUSION_TOLERANCE_M: f64 = 1e-6;

/// Tag mixed into the seed for per-camera lens variation (so it never collides with a frame seed).
const LENS_STREAM: u64 = 0x4c45_4e53_0000_0000;

/// The splitmix64 finaliser: a bijective 64-bit mix.
pub fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Seed of the random generator behind camera `camera`'s frame at genlock tick `tick`:
/// `splitmix64(splitmix64(seed) ^ (camera << 48) ^ tick)`. The generator is
/// `rand_pcg::Pcg64Mcg::seed_from_u64(frame_seed(..))`. Distinct for every (camera, tick) with
/// tick < 2^48 (over 18 000 years at 480 Hz).
pub fn frame_seed(seed: u64, camera: usize, tick: u64) -> u64 {
    splitmix64(splitmix64(seed) ^ ((camera as u64) << 48) ^ tick)
}

/// What one camera emitted for one genlock tick.
#[derive(Debug, Clone, PartialEq)]
pub struct SimCameraFrame {
    /// The frame was lost: no sample is delivered for this tick (the sequence number skips it).
    pub dropped: bool,
    /// The blobs, in random order.
    pub centroids: Vec<Centroid>,
    /// For each blob, the index of the marker it images; `None` for reflections and merged blobs.
    pub truth: Vec<Option<usize>>,
}

/// Why a marker did or did not make it into a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MarkerStatus {
    /// Emitted as its own blob.
    Emitted,
    /// Visible, but its image merged with another marker's.
    Merged,
    /// Hidden behind a body capsule.
    Occluded,
    /// Projects outside the sensor (or too close to its edge).
    OutOfImage,
    /// Behind the camera.
    Behind,
    /// The whole frame was dropped.
    Dropped,
    /// An active marker whose LED is off in this frame ([`crate::active`]): no blob in any camera.
    Dark,
}

/// The world as the cameras see it at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// Marker centres, world, m.
    pub markers: Vec<Point3<f64>>,
    /// Body capsules, world.
    pub capsules: Vec<WorldCapsule>,
    /// Marker radius, m.
    pub marker_radius_m: f64,
}

/// The ground-truth cameras of the ring described in the [module docs](self).
pub fn ring_cameras(config: &StageConfig) -> Vec<CameraModel> {
    let n = config.cameras as usize;
    let target = Point3::new(LOOK_AT[0], LOOK_AT[1], LOOK_AT[2]);
    (0..n)
        .map(|i| {
            let azimuth = std::f64::consts::TAU * i as f64 / n as f64;
            let height = if i % 2 == 0 { LOW_HEIGHT_M } else { HIGH_HEIGHT_M };
            let eye = Point3::new(config.ring_radius_m * azimuth.cos(), config.ring_radius_m * azimuth.sin(), height);
            let mut rng = Pcg64Mcg::seed_from_u64(frame_seed(config.seed ^ LENS_STREAM, i, 0));
            let mut u = || rng.gen_range(-1.0..=1.0);
            let d = config.distortion;
            let distortion = Distortion {
                k1: d[0] * (1.0 + 0.1 * u()),
                k2: d[1] * (1.0 + 0.1 * u()),
                p1: d[2] * (1.0 + 0.1 * u()),
                p2: d[3] * (1.0 + 0.1 * u()),
                k3: d[4] * (1.0 + 0.1 * u()),
            };
            let cx = (config.width as f64 - 1.0) / 2.0 + 3.0 * u();
            let cy = (config.height as f64 - 1.0) / 2.0 + 3.0 * u();
            CameraModel {
                name: format!("cam{i}"),
                width: config.width,
                height: config.height,
                intrinsics: Intrinsics { fx: config.focal_px, fy: config.focal_px, cx, cy, skew: 0.0 },
                distortion,
                camera_from_world: look_at(&eye, &target, &Vector3::z()),
            }
        })
        .collect()
}

/// A camera at `eye` looking at `target` with world `up` appearing up in the image: the same frame as
/// [`CameraFromWorld::look_at`] (rows of the rotation: right, down, forward), but converted to a
/// quaternion with Shepperd's closed form. (`CameraFromWorld::look_at` uses nalgebra's iterative
/// `UnitQuaternion::from_matrix`, which starts from the identity and stays there for rotations of
/// 180 degrees, e.g. a camera on +y looking back at the origin.)
pub fn look_at(eye: &Point3<f64>, target: &Point3<f64>, up: &Vector3<f64>) -> CameraFromWorld {
    let z = (target - eye).normalize();
    let x = z.cross(up).normalize();
    let y = z.cross(&x);
    let r = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = -(rot * eye.coords);
    CameraFromWorld(Isometry3::from_parts(Translation3::from(t), rot))
}

/// Tag mixed into the seed for the free-running cameras' clocks.
const CLOCK_STREAM: u64 = 0x434c_4f43_0000_0000;
/// Tag mixed into the seed for the free-running cameras' stamp jitter.
const JITTER_STREAM: u64 = 0x4a49_5454_0000_0000;

/// The clock of a free-running camera ([`StageConfig::free_running`]).
///
/// The camera's crystal runs `drift_ppm` fast (negative: slow), so its frame period in stage seconds is
/// `1 / (rate_hz (1 + drift_ppm 1e-6))`; its frame `k` is exposed (mid-exposure) at stage time
/// `offset_s + k period_s`. The host clock is the stage clock (the stage runs on CLOCK_MONOTONIC), so the
/// kernel would stamp frame `k` at that time plus a stamp jitter ([`timestamp_jitter_s`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraClock {
    /// Stage time of frame 0, s.
    pub offset_s: f64,
    /// Rate error, ppm (positive: the camera runs fast).
    pub drift_ppm: f64,
    /// Frame period in stage seconds.
    pub period_s: f64,
    /// How late the camera's host stamps are, s (`camera-stamp-latency-max-s`): the stamp of frame
    /// `k` is `frame_time_s(k) + stamp_latency_s` plus the jitter. 0 unless configured.
    pub stamp_latency_s: f64,
}

impl CameraClock {
    /// Stage time (mid-exposure) of frame `frame`, s.
    pub fn frame_time_s(&self, frame: u64) -> f64 {
        self.offset_s + frame as f64 * self.period_s
    }

    /// The camera's true frame rate, Hz.
    pub fn rate_hz(&self) -> f64 {
        1.0 / self.period_s
    }

    /// The last frame exposed at or before stage time `t` (`None` before frame 0).
    pub fn frame_at_or_before(&self, t: f64) -> Option<u64> {
        if t.is_nan() || t < self.offset_s {
            return None;
        }
        let k = ((t - self.offset_s) / self.period_s).floor() as u64;
        // Guard the rounding of the division (either way).
        Some(if self.frame_time_s(k) > t {
            k.saturating_sub(1)
        } else if self.frame_time_s(k + 1) <= t {
            k + 1
        } else {
            k
        })
    }
}

/// The clocks of every camera of a free-running ring (stamp latency uniform in `[0,
/// camera-stamp-latency-max-s)`, drawn after the offset and drift): offset uniform in `[0, camera-clock-offset-max-s)`
/// and drift uniform in `[-camera-drift-ppm, camera-drift-ppm]`, drawn from the seed (one generator per
/// camera, so adding cameras leaves the others' clocks alone), then replaced by `camera-clocks` entries.
pub fn camera_clocks(config: &StageConfig) -> Vec<CameraClock> {
    (0..config.cameras as usize)
        .map(|i| {
            let mut rng = Pcg64Mcg::seed_from_u64(frame_seed(config.seed ^ CLOCK_STREAM, i, 0));
            let u_offset: f64 = rng.gen();
            let u_drift: f64 = rng.gen_range(-1.0..=1.0);
            // Drawn third, so the offset and drift of a seed stay what they were before latencies.
            let u_latency: f64 = rng.gen();
            let mut offset_s = u_offset * config.camera_clock_offset_max_s;
            let mut drift_ppm = u_drift * config.camera_drift_ppm;
            let mut stamp_latency_s = u_latency * config.camera_stamp_latency_max_s;
            for c in config.camera_clocks.iter().filter(|c| c.camera as usize == i) {
                offset_s = c.offset_s.unwrap_or(offset_s);
                drift_ppm = c.drift_ppm.unwrap_or(drift_ppm);
                stamp_latency_s = c.stamp_latency_s.unwrap_or(stamp_latency_s);
            }
            CameraClock {
                offset_s,
                drift_ppm,
                period_s: 1.0 / (config.rate_hz * (1.0 + drift_ppm * 1e-6)),
                stamp_latency_s,
            }
        })
        .collect()
}

/// The jitter of free-running camera `camera`'s host stamp of frame `frame`, s: Gaussian with standard
/// deviation `camera-jitter-us`, from `Pcg64Mcg::seed_from_u64(frame_seed(seed ^ JITTER_STREAM, camera,
/// frame))`.
pub fn timestamp_jitter_s(config: &StageConfig, camera: usize, frame: u64) -> f64 {
    let mut rng = Pcg64Mcg::seed_from_u64(frame_seed(config.seed ^ JITTER_STREAM, camera, frame));
    let n: f64 = rng.sample(StandardNormal);
    n * config.camera_jitter_us * 1e-6
}

/// Exposure over which a flash is integrated, s: the simulated cameras' default exposure (1000 us; a
/// changed exposure setting does not change it).
pub const FLASH_EXPOSURE_S: f64 = 1e-3;
/// Area of a flash's blob in a wholly lit exposure, pixels (a disc about 80 px in radius).
pub const FLASH_AREA_PX: f64 = 20_000.0;
/// Where the flash fires, world, m: above the middle of the volume (a flash on a stand).
pub const FLASH_POSITION: [f64; 3] = [0.0, 0.0, 2.4];

/// The blob a flash (`flash-at-s`, lit for `flash-duration-s`) leaves in a camera frame exposed over
/// `[t_mid - e/2, t_mid + e/2]` (`e` = [`FLASH_EXPOSURE_S`]); `None` when no flash lit it.
///
/// Model: a photographic flash or LED slate in view saturates a disc of sensor around its image;
/// the blob's area is taken proportional to the light the exposure collected, i.e. to the fraction
/// `f` of the exposure the flash was lit: area = `f` [`FLASH_AREA_PX`] (at least 1 px), at the
/// projection of [`FLASH_POSITION`] (the image centre when that is off the sensor). A blob camera
/// reports this one very large blob (its threshold keeps the glow around it together); the
/// estimator in `mocap_engine::reconstruct::sync` times the flash's onset from the fractions.
pub fn flash_blob(config: &StageConfig, camera: &CameraModel, t_mid: f64) -> Option<Centroid> {
    let e = FLASH_EXPOSURE_S;
    let lit: f64 = config
        .flash_at_s
        .iter()
        .map(|&on| ((t_mid + 0.5 * e).min(on + config.flash_duration_s) - (t_mid - 0.5 * e).max(on)).max(0.0))
        .sum();
    if lit <= 0.0 {
        return None;
    }
    let p = Point3::new(FLASH_POSITION[0], FLASH_POSITION[1], FLASH_POSITION[2]);
    let px = camera.project(&p).filter(|q| camera.in_image(q)).unwrap_or_else(|| {
        nalgebra::Point2::new((camera.width as f64 - 1.0) / 2.0, (camera.height as f64 - 1.0) / 2.0)
    });
    let area = (FLASH_AREA_PX * (lit / e).min(1.0)).max(1.0);
    Some(Centroid { x: px.x, y: px.y, area: area as f32 })
}

/// A visible marker's image before noise: exact pixel position (the projection of the marker's centre,
/// distortion included, pixel-centre convention) and radius.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// Index of the marker in [`Scene::markers`].
    pub marker: usize,
    /// Column of the projected centre, pixels.
    pub x: f64,
    /// Row of the projected centre, pixels.
    pub y: f64,
    /// Radius of the marker's image disc, pixels: `fx * marker_radius / depth`.
    pub radius_px: f64,
}

/// Which markers one camera sees at one instant and which of their images merge: steps 2 and 3 of the
/// recipe in the [module docs](self), without random numbers. Shared by [`render`] (centroids) and
/// [`crate::image`] (pixels), so both camera outputs have the same truth.
#[derive(Debug, Clone, PartialEq)]
pub struct Visibility {
    /// The visible markers (in the image, in front of the camera, not occluded), in marker order.
    pub candidates: Vec<Candidate>,
    /// For each candidate, the index (into `candidates`) of the first member of its merged group: a
    /// candidate whose group is itself alone is its own blob.
    pub group: Vec<usize>,
    /// Every marker's status: `Emitted` (its own blob), `Merged`, `Occluded`, `OutOfImage` or `Behind`.
    pub status: Vec<MarkerStatus>,
}

/// Whether camera `camera_index`'s frame at `tick` is lost (step 1 of the recipe): the first uniform
/// draw of the frame's generator is below `drop-probability`.
pub fn frame_dropped(config: &StageConfig, camera_index: usize, tick: u64) -> bool {
    let mut rng = Pcg64Mcg::seed_from_u64(frame_seed(config.seed, camera_index, tick));
    let drop_draw: f64 = rng.gen();
    drop_draw < config.drop_probability
}

/// Project, cull and occlude the markers of `scene` for `camera`, and merge touching image discs (steps
/// 2 and 3 of the [module docs](self)).
pub fn visibility(camera: &CameraModel, scene: &Scene) -> Visibility {
    visibility_lit(camera, scene, None)
}

/// As [`visibility`], with the markers whose `lit` entry is `false` (active markers whose LED is off,
/// [`crate::active`]) skipped before anything else ([`MarkerStatus::Dark`]: no candidate, no merge).
/// `None`, or a marker beyond `lit`, is lit.
pub fn visibility_lit(camera: &CameraModel, scene: &Scene, lit: Option<&[bool]>) -> Visibility {
    let n = scene.markers.len();
    let centre = camera.center();
    let mr = scene.marker_radius_m;
    let (w, h) = (camera.width as f64, camera.height as f64);
    // Bounding spheres of the capsules, for a cheap first rejection in the occlusion test.
    let bounds: Vec<(Point3<f64>, f64)> =
        scene.capsules.iter().map(|c| (nalgebra::center(&c.a, &c.b), 0.5 * (c.b - c.a).norm() + c.radius_m)).collect();
    let mut status = vec![MarkerStatus::Behind; n];
    let mut cands: Vec<Candidate> = Vec::with_capacity(n);
    for (i, m) in scene.markers.iter().enumerate() {
        if lit.and_then(|l| l.get(i)) == Some(&false) {
            status[i] = MarkerStatus::Dark;
            continue;
        }
        let pc = camera.camera_from_world.0 * m;
        if pc.z <= 0.05 {
            continue;
        }
        let Some(px) = camera.project(m) else { continue };
        let radius_px = camera.intrinsics.fx * mr / pc.z;
        let margin = radius_px + 1.0;
        if !(px.x >= -0.5 + margin && px.x <= w - 0.5 - margin && px.y >= -0.5 + margin && px.y <= h - 0.5 - margin) {
            status[i] = MarkerStatus::OutOfImage;
            continue;
        }
        let ray = m - centre;
        let len = ray.norm();
        let end = centre + ray * ((len - mr).max(0.0) / len);
        let occluded = scene.capsules.iter().zip(&bounds).any(|(c, (bc, br))| {
            if point_segment_distance_sq(bc, &centre, &end) >= br * br {
                return false;
            }
            let r = c.radius_m - OCCLUSION_TOLERANCE_M;
            segment_segment_distance_sq(&centre, &end, &c.a, &c.b) < r * r
        });
        if occluded {
            status[i] = MarkerStatus::Occluded;
            continue;
        }
        cands.push(Candidate { marker: i, x: px.x, y: px.y, radius_px });
    }

    // Merge touching discs (union-find over the candidates; the root of a group is its lowest index).
    let mut parent: Vec<usize> = (0..cands.len()).collect();
    fn find(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    for a in 0..cands.len() {
        for b in (a + 1)..cands.len() {
            let (ca, cb) = (&cands[a], &cands[b]);
            let reach = ca.radius_px + cb.radius_px + MERGE_GAP_PX;
            let (dx, dy) = (ca.x - cb.x, ca.y - cb.y);
            if dx * dx + dy * dy < reach * reach {
                let (ra, rb) = (find(&mut parent, a), find(&mut parent, b));
                if ra != rb {
                    parent[ra.max(rb)] = ra.min(rb);
                }
            }
        }
    }
    let group: Vec<usize> = (0..cands.len()).map(|k| find(&mut parent, k)).collect();
    let mut members = vec![0usize; cands.len()];
    for &g in &group {
        members[g] += 1;
    }
    for (c, &g) in cands.iter().zip(&group) {
        status[c.marker] = if members[g] == 1 { MarkerStatus::Emitted } else { MarkerStatus::Merged };
    }
    Visibility { candidates: cands, group, status }
}

/// Running sums of one blob: area, area-weighted x and y, member count, first member's marker.
#[derive(Debug, Clone, Copy)]
struct BlobSum {
    area: f64,
    ax: f64,
    ay: f64,
    members: usize,
    marker: usize,
}

/// Render one camera's frame; also returns every marker's [`MarkerStatus`]. See the
/// [module docs](self) for the exact recipe.
pub fn render(
    config: &StageConfig,
    camera_index: usize,
    camera: &CameraModel,
    tick: u64,
    scene: &Scene,
) -> (SimCameraFrame, Vec<MarkerStatus>) {
    render_lit(config, camera_index, camera, tick, scene, None)
}

/// As [`render`], with the markers whose `lit` entry is `false` dark ([`visibility_lit`]). The random
/// draws are the same as [`render`]'s (every marker's noise is drawn whether it shows or not), so a
/// lit marker's blob is where [`render`] puts it unless its merging changed.
pub fn render_lit(
    config: &StageConfig,
    camera_index: usize,
    camera: &CameraModel,
    tick: u64,
    scene: &Scene,
    lit: Option<&[bool]>,
) -> (SimCameraFrame, Vec<MarkerStatus>) {
    let n = scene.markers.len();
    let mut rng = Pcg64Mcg::seed_from_u64(frame_seed(config.seed, camera_index, tick));
    let drop_draw: f64 = rng.gen();
    if drop_draw < config.drop_probability {
        let frame = SimCameraFrame { dropped: true, centroids: Vec::new(), truth: Vec::new() };
        return (frame, vec![MarkerStatus::Dropped; n]);
    }
    let noise: Vec<(f64, f64)> =
        (0..n).map(|_| (rng.sample::<f64, _>(StandardNormal), rng.sample::<f64, _>(StandardNormal))).collect();

    let (w, h) = (camera.width as f64, camera.height as f64);
    let Visibility { candidates: cands, group, status } = visibility_lit(camera, scene, lit);

    // Accumulate the blobs per root.
    let mut acc: Vec<Option<BlobSum>> = vec![None; cands.len()];
    for (k, c) in cands.iter().enumerate() {
        let root = group[k];
        let (nx, ny) = noise[c.marker];
        let sigma = config.noise_px * std::f64::consts::FRAC_1_SQRT_2;
        let x = (c.x + sigma * nx).clamp(-0.5, w - 0.5);
        let y = (c.y + sigma * ny).clamp(-0.5, h - 0.5);
        let area = (std::f64::consts::PI * c.radius_px * c.radius_px).max(1.0);
        let e = acc[root].get_or_insert(BlobSum { area: 0.0, ax: 0.0, ay: 0.0, members: 0, marker: c.marker });
        e.area += area;
        e.ax += area * x;
        e.ay += area * y;
        e.members += 1;
    }
    let mut blobs: Vec<(Centroid, Option<usize>)> = Vec::with_capacity(cands.len() + 4);
    for b in acc.into_iter().flatten() {
        let truth = if b.members == 1 { Some(b.marker) } else { None };
        blobs.push((Centroid { x: b.ax / b.area, y: b.ay / b.area, area: b.area as f32 }, truth));
    }
    // Reflections.
    let count = if config.false_blobs_per_frame > 0.0 {
        Poisson::new(config.false_blobs_per_frame).map_or(0, |d| d.sample(&mut rng) as usize)
    } else {
        0
    };
    for _ in 0..count {
        let x = rng.gen_range(-0.5..(w - 0.5));
        let y = rng.gen_range(-0.5..(h - 0.5));
        let area: f64 = rng.gen_range(1.0..4.0);
        blobs.push((Centroid { x, y, area: area as f32 }, None));
    }
    blobs.shuffle(&mut rng);
    let (centroids, truth) = blobs.into_iter().unzip();
    (SimCameraFrame { dropped: false, centroids, truth }, status)
}

#[cfg(test)]
#[allow(clippy::float_cmp)] // exact grid coordinates are compared with exact literals
mod tests {
    use std::time::Instant;

    use super::*;
    use crate::performer::MARKER_ORDER;
    use crate::stage::Stage;

    fn stage_with(f: impl FnOnce(&mut StageConfig)) -> Stage {
        let mut cfg = StageConfig::default();
        f(&mut cfg);
        Stage::new(cfg).unwrap()
    }

    fn marker(name: &str) -> usize {
        MARKER_ORDER.iter().position(|n| *n == name).unwrap()
    }

    /// Every camera of rings of 2..=32 looks at its target: the target projects onto the principal
    /// point (1e-9 px) and world up is image up.
    #[test]
    fn every_ring_camera_looks_at_the_target() {
        for n in 2..=32 {
            let cfg = StageConfig { cameras: n, ..StageConfig::default() };
            for cam in ring_cameras(&cfg) {
                let target = Point3::new(LOOK_AT[0], LOOK_AT[1], LOOK_AT[2]);
                let px = cam.project(&target).unwrap();
                let k = cam.intrinsics;
                assert!((px.x - k.cx).abs() < 1e-9 && (px.y - k.cy).abs() < 1e-9, "{} of {n}: {px}", cam.name);
                let above = cam.project(&(target + Vector3::new(0.0, 0.0, 0.5))).unwrap();
                assert!(above.y < px.y);
                let rot = cam.camera_from_world.0.rotation.to_rotation_matrix();
                assert!((rot.matrix().determinant() - 1.0).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn render_is_a_pure_function_of_seed_camera_and_tick() {
        let a = Stage::new(StageConfig::default()).unwrap();
        let b = Stage::new(StageConfig::default()).unwrap();
        for tick in [0u64, 1, 999, 123_456] {
            for cam in 0..8 {
                let fa = a.render(cam, tick);
                assert_eq!(fa, a.render(cam, tick));
                assert_eq!(fa, b.render(cam, tick));
            }
        }
        assert_ne!(a.render(0, 5), a.render(0, 6));
        assert_ne!(a.render(0, 5), a.render(1, 5));
        let other = stage_with(|c| c.seed = 2);
        assert_ne!(a.render(0, 5), other.render(0, 5));
        assert_ne!(a.calibration(), other.calibration(), "lens variation follows the seed");
    }

    /// Coverage of the default ring (radius 4 m, f = 1150 px: a 58 degree lens like the stage cameras of
    /// this class): every point of a 0.25 m grid over the floor area the performer uses (|x|, |y| <= 1.75 m)
    /// from the floor to 2 m projects inside the sensor of at least 4 of the 8 cameras (occlusion aside),
    /// and the whole 4 x 4 x 2.5 m volume of at least 2.
    #[test]
    fn volume_is_covered_by_enough_cameras() {
        let s = Stage::new(StageConfig::default()).unwrap();
        let seen =
            |p: &Point3<f64>| s.cameras().iter().filter(|c| c.project(p).is_some_and(|px| c.in_image(&px))).count();
        let grid = |half: f64, top: f64, step: f64| {
            let n = (2.0 * half / step).round() as i32;
            let nz = (top / step).round() as i32;
            let mut pts = Vec::new();
            for i in 0..=n {
                for j in 0..=n {
                    for k in 0..=nz {
                        pts.push(Point3::new(
                            -half + f64::from(i) * step,
                            -half + f64::from(j) * step,
                            f64::from(k) * step,
                        ));
                    }
                }
            }
            pts
        };
        for p in grid(1.75, 2.0, 0.25) {
            assert!(seen(&p) >= 4, "{p} is in view of only {} cameras", seen(&p));
        }
        for p in grid(2.0, 2.5, 0.25) {
            assert!(seen(&p) >= 2, "{p} is in view of only {} cameras", seen(&p));
        }
    }

    /// Centroid noise: compare every single-marker blob with the exact projection of its truth marker.
    /// Over ~100 000 blobs the mean error must be within 0.01 px of zero (4 standard errors are
    /// 0.004 px), the per-axis standard deviation within 10 % of `noise_px / sqrt(2)`, and the radial
    /// RMS within 10 % of `noise_px`.
    #[test]
    fn noise_statistics_match_the_configuration() {
        let s = stage_with(|c| {
            c.false_blobs_per_frame = 0.0;
            c.noise_px = 0.3;
        });
        let (mut n, mut sx, mut sy, mut sxx, mut syy) = (0usize, 0.0, 0.0, 0.0, 0.0);
        for tick in (0..6000u64).step_by(17) {
            let scene = s.scene(tick);
            for (cam_i, cam) in s.cameras().iter().enumerate() {
                let frame = s.render(cam_i, tick);
                for (c, t) in frame.centroids.iter().zip(&frame.truth) {
                    let Some(m) = t else { continue };
                    let exact = cam.project(&scene.markers[*m]).unwrap();
                    let (dx, dy) = (c.x - exact.x, c.y - exact.y);
                    n += 1;
                    sx += dx;
                    sy += dy;
                    sxx += dx * dx;
                    syy += dy * dy;
                }
            }
        }
        let nf = n as f64;
        let (mx, my) = (sx / nf, sy / nf);
        let (sdx, sdy) = ((sxx / nf - mx * mx).sqrt(), (syy / nf - my * my).sqrt());
        println!("noise over {n} blobs: mean ({mx:.4}, {my:.4}) px, sigma ({sdx:.4}, {sdy:.4}) px");
        assert!(n > 50_000);
        assert!(mx.abs() < 0.01 && my.abs() < 0.01);
        let axis = 0.3 * std::f64::consts::FRAC_1_SQRT_2;
        assert!((sdx - axis).abs() < 0.1 * axis && (sdy - axis).abs() < 0.1 * axis);
        let radial = ((sxx + syy) / nf).sqrt();
        assert!((radial - 0.3).abs() < 0.03, "radial RMS {radial}");
    }

    /// A constructed case: a vertical torso capsule (r 0.15 m) at the origin, one marker on its front
    /// (+x) and one on its back, each resting on the surface. A camera in front sees the front marker
    /// and not the back one; a camera behind, the reverse; a camera at the side sees both, because each
    /// marker's sphere sticks out past the silhouette.
    #[test]
    fn occlusion_constructed_case() {
        let cfg = StageConfig { noise_px: 0.0, false_blobs_per_frame: 0.0, ..StageConfig::default() };
        let mr = 0.007;
        let r = 0.15;
        let scene = Scene {
            markers: vec![Point3::new(r + mr, 0.0, 1.2), Point3::new(-(r + mr), 0.0, 1.2)],
            capsules: vec![WorldCapsule { a: Point3::new(0.0, 0.0, 0.8), b: Point3::new(0.0, 0.0, 1.5), radius_m: r }],
            marker_radius_m: mr,
        };
        let cam_at = |x: f64, y: f64| {
            let mut c = ring_cameras(&cfg).remove(0);
            c.camera_from_world = look_at(&Point3::new(x, y, 1.2), &Point3::new(0.0, 0.0, 1.2), &Vector3::z());
            c
        };
        let status = |x: f64, y: f64| render(&cfg, 0, &cam_at(x, y), 0, &scene).1;
        assert_eq!(status(5.0, 0.0), vec![MarkerStatus::Emitted, MarkerStatus::Occluded]);
        assert_eq!(status(-5.0, 0.0), vec![MarkerStatus::Occluded, MarkerStatus::Emitted]);
        assert_eq!(status(0.0, 5.0), vec![MarkerStatus::Emitted, MarkerStatus::Emitted]);
        // From 45 degrees behind, the back marker is hidden.
        assert_eq!(status(3.5, 3.5)[1], MarkerStatus::Occluded);
        // A marker is never hidden by the capsule it rests on when seen straight on.
        let (frame, _) = render(&cfg, 0, &cam_at(5.0, 0.0), 0, &scene);
        assert_eq!(frame.truth, vec![Some(0)]);
    }

    /// The same with the performer: standing still at (1.2, 0) facing +y, camera 2 (at azimuth 90 deg)
    /// faces the performer's front, camera 6 its back.
    #[test]
    fn occlusion_on_the_performer() {
        let s = stage_with(|c| {
            c.walk_speed_m_s = 0.0;
            c.false_blobs_per_frame = 0.0;
        });
        let (_, front) = s.render_detailed(2, 0);
        let (_, back) = s.render_detailed(6, 0);
        for name in ["T10", "RBAK", "LPSI", "RPSI", "C7"] {
            assert_eq!(front[marker(name)], MarkerStatus::Occluded, "{name} from the front");
            assert_eq!(back[marker(name)], MarkerStatus::Emitted, "{name} from behind");
        }
        for name in ["STRN", "CLAV", "LASI", "RASI", "LFHD", "RFHD"] {
            assert_eq!(front[marker(name)], MarkerStatus::Emitted, "{name} from the front");
            assert_eq!(back[marker(name)], MarkerStatus::Occluded, "{name} from behind");
        }
    }

    #[test]
    fn close_markers_merge_into_one_untruthed_blob() {
        let cfg = StageConfig { false_blobs_per_frame: 0.0, ..StageConfig::default() };
        let cam = ring_cameras(&cfg).remove(0);
        let scene = Scene {
            markers: vec![Point3::new(0.0, 0.0, 1.0), Point3::new(0.0, 0.01, 1.0), Point3::new(0.0, 0.5, 1.0)],
            capsules: Vec::new(),
            marker_radius_m: 0.007,
        };
        let (frame, status) = render(&cfg, 0, &cam, 3, &scene);
        assert_eq!(status, vec![MarkerStatus::Merged, MarkerStatus::Merged, MarkerStatus::Emitted]);
        assert_eq!(frame.centroids.len(), 2);
        let merged = frame.truth.iter().position(|t| t.is_none()).unwrap();
        let a = cam.project(&scene.markers[0]).unwrap();
        let b = cam.project(&scene.markers[1]).unwrap();
        let c = frame.centroids[merged];
        assert!((c.x - 0.5 * (a.x + b.x)).abs() < 1.5 && (c.y - 0.5 * (a.y + b.y)).abs() < 1.5);
        let single = frame.centroids[1 - merged];
        assert!(c.area > 1.8 * single.area, "merged area is the sum");
    }

    /// Reflections: Poisson with the configured mean (0.5; over 32 000 frames the standard error of the
    /// mean is 0.004, allow 0.02), inside the sensor, areas 1..4 px. Drops: the configured probability
    /// (0.3; standard error 0.0026, allow 0.013).
    #[test]
    fn reflections_and_drops_follow_their_rates() {
        let cfg = StageConfig { drop_probability: 0.3, ..StageConfig::default() };
        let cams = ring_cameras(&cfg);
        let empty = Scene { markers: Vec::new(), capsules: Vec::new(), marker_radius_m: 0.007 };
        let (mut frames, mut dropped, mut blobs) = (0usize, 0usize, 0usize);
        for tick in 0..4000u64 {
            for (i, cam) in cams.iter().enumerate() {
                let (f, _) = render(&cfg, i, cam, tick, &empty);
                frames += 1;
                dropped += usize::from(f.dropped);
                blobs += f.centroids.len();
                for c in &f.centroids {
                    assert!(cam.in_image(&nalgebra::Point2::new(c.x, c.y)));
                    assert!((1.0..4.0).contains(&c.area));
                }
                assert!(f.truth.iter().all(Option::is_none));
            }
        }
        let drop_rate = dropped as f64 / frames as f64;
        let blob_rate = blobs as f64 / (frames - dropped) as f64;
        println!("drop rate {drop_rate:.4}, reflections per frame {blob_rate:.4}");
        assert!((drop_rate - 0.3).abs() < 0.013);
        assert!((blob_rate - 0.5).abs() < 0.02, "{blob_rate}");
    }

    /// Over 10 s of the default stage, how many cameras see each marker; at least 90 % of the markers
    /// must be seen by two or more cameras, on average over the ticks.
    #[test]
    fn markers_are_seen_by_at_least_two_cameras() {
        let s = Stage::new(StageConfig::default()).unwrap();
        let ticks = (10.0 * s.config().rate_hz) as u64;
        let mut histogram = [0usize; 9];
        let mut frac_sum = 0.0;
        let mut worst: f64 = 1.0;
        for tick in 0..ticks {
            let truth = s.truth(tick);
            let two = truth.seen_by.iter().filter(|m| m.count_ones() >= 2).count();
            for m in &truth.seen_by {
                histogram[m.count_ones() as usize] += 1;
            }
            let f = two as f64 / truth.seen_by.len() as f64;
            frac_sum += f;
            worst = worst.min(f);
        }
        let mean = frac_sum / ticks as f64;
        let total: usize = histogram.iter().sum();
        let dist: Vec<String> = histogram
            .iter()
            .enumerate()
            .map(|(k, n)| format!("{k}:{:.1}%", 100.0 * *n as f64 / total as f64))
            .collect();
        println!("cameras per marker over {ticks} ticks: {}", dist.join(" "));
        println!("markers seen by >= 2 cameras: mean {:.2} %, worst tick {:.2} %", 100.0 * mean, 100.0 * worst);
        assert!(mean >= 0.90, "{mean}");
    }

    /// Rendering cost: all 8 cameras of one tick, each through `Stage::render` (which recomputes the
    /// pose, as each camera driver does). Must be well under 1 ms per tick in a release build.
    #[test]
    fn render_is_fast() {
        let s = Stage::new(StageConfig::default()).unwrap();
        let ticks = 2000u64;
        let mut blobs = 0usize;
        let t0 = Instant::now();
        for tick in 0..ticks {
            for cam in 0..8 {
                blobs += s.render(cam, tick).centroids.len();
            }
        }
        let per_tick = t0.elapsed().as_secs_f64() / ticks as f64;
        let t1 = Instant::now();
        for tick in 0..ticks / 4 {
            std::hint::black_box(s.truth(tick));
        }
        let truth = t1.elapsed().as_secs_f64() / (ticks / 4) as f64;
        println!(
            "render: {:.1} us per tick for 8 cameras ({:.1} us per camera, {:.1} blobs per frame); truth(): {:.1} us",
            per_tick * 1e6,
            per_tick * 1e6 / 8.0,
            blobs as f64 / (ticks * 8) as f64,
            truth * 1e6
        );
        if !cfg!(debug_assertions) {
            assert!(per_tick < 0.5e-3, "{per_tick}");
        }
    }

    /// A flash from 1.0 s for 50 ms: frames of a free-running camera whose 1 ms exposure it lights
    /// wholly carry one blob of FLASH_AREA_PX, the frames it lights in part a blob of the lit fraction
    /// (closed form), the others none; stamp latencies are drawn in [0, max) and overridable.
    #[test]
    fn flash_blobs_and_stamp_latency() {
        let stage = stage_with(|c| {
            c.free_running = true;
            c.flash_at_s = vec![1.0];
            c.false_blobs_per_frame = 0.0;
            c.camera_stamp_latency_max_s = 0.008;
            c.camera_clocks.push(crate::config::CameraClockConfig {
                camera: 1,
                offset_s: None,
                drift_ppm: None,
                stamp_latency_s: Some(0.0),
            });
        });
        let cfg = stage.config().clone();
        let clocks = camera_clocks(&cfg);
        assert!(clocks.iter().all(|c| (0.0..0.008).contains(&c.stamp_latency_s)));
        assert!(clocks[0].stamp_latency_s > 0.0 && clocks[1].stamp_latency_s == 0.0);
        let without = camera_clocks(&StageConfig { camera_stamp_latency_max_s: 0.0, ..cfg.clone() });
        assert_eq!(without[0].offset_s, clocks[0].offset_s, "latency draws leave the offsets alone");
        let clk = clocks[0];
        let (mut full, mut partial) = (0, 0);
        for k in clk.frame_at_or_before(0.98).unwrap()..clk.frame_at_or_before(1.07).unwrap() {
            let t = clk.frame_time_s(k);
            let f = stage.render_free(0, k);
            let big: Vec<f32> = f.centroids.iter().map(|c| c.area).filter(|a| *a > 500.0).collect();
            let e = FLASH_EXPOSURE_S;
            let lit = ((t + e / 2.0).min(1.05) - (t - e / 2.0).max(1.0)).max(0.0) / e;
            if lit <= 0.0 {
                assert!(big.is_empty(), "frame {k} at {t}: {big:?}");
                continue;
            }
            let flash = f.centroids.last().unwrap().area as f64;
            assert!((flash - (FLASH_AREA_PX * lit).max(1.0)).abs() < 0.01, "frame {k}: {flash} vs {lit}");
            assert_eq!(*f.truth.last().unwrap(), None);
            if lit >= 1.0 - 1e-9 {
                full += 1;
            } else {
                partial += 1;
            }
        }
        assert!(full >= 5, "{full} wholly lit frames in 50 ms");
        assert!(partial <= 2);
    }
}
