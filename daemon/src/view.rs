//! `mocap view FILE|TAKE_DIR --out OUT.gif|OUT.png [--frames A:B] [--view front|side|top|CAMERA]`: the
//! stick figure, drawn headless. Markers as dots, bones as lines (skeleton formats), the floor grid
//! (0.5 m squares on z = 0), the frame number. A GIF is the animation (at most 25 frames a second of
//! the motion's time, every frame when slower); a PNG is one frame, or a strip of up to 8 evenly spaced
//! frames when the range holds more than one.
//!
//! Views (world Z up, metres; BVH and Acclaim files are Y up and turned Z up, x kept):
//! `front` looks along +y (screen right = +x, up = +z), `side` looks along -x (right = +y), `top`
//! looks down (right = +x, up = +y); a camera name of a take's calibration draws through that camera.

use std::path::{Path, PathBuf};

use mocap_engine::camera::CameraModel;
use mocap_engine::formats::{asf_amc, bvh, c3d};
use nalgebra::{Point2, Point3};

use crate::plot::{Canvas, Rgb, BLACK, WHITE};

/// Errors of `mocap view`.
#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    /// The input could not be read.
    #[error("{0}")]
    Input(String),
    /// A bad option.
    #[error("{0}")]
    Usage(String),
    /// The output could not be written.
    #[error("cannot write {path}: {detail}")]
    Write {
        /// The output.
        path: String,
        /// Why.
        detail: String,
    },
}

/// Motion to draw: points per frame (world, Z up, metres) and the bones between them.
#[derive(Debug, Clone, Default)]
pub struct Motion {
    /// Frames per second.
    pub rate_hz: f64,
    /// `frames[f][p]`, `None` where the point is missing.
    pub frames: Vec<Vec<Option<Point3<f64>>>>,
    /// Lines between point indices.
    pub bones: Vec<(usize, usize)>,
    /// The take's cameras (for `--view CAMERA`).
    pub cameras: Vec<CameraModel>,
}

/// BVH and Acclaim files are Y up: turn them Z up (x kept, y -> z, z -> -y).
fn y_up_to_z_up(p: [f64; 3], scale: f64) -> Point3<f64> {
    Point3::new(p[0] * scale, -p[2] * scale, p[1] * scale)
}

/// Read a motion file or take folder. `asf` names the skeleton of an AMC (default: the `.asf` beside
/// it whose name starts the AMC's name).
pub fn load(path: &Path, asf: Option<&Path>) -> Result<Motion, ViewError> {
    let name = path.display().to_string();
    let read_text = |p: &Path| {
        std::fs::read_to_string(p).map_err(|e| ViewError::Input(format!("cannot read {}: {e}", p.display())))
    };
    if path.is_dir() {
        let take = crate::take::TakeContents::read(path).map_err(|e| ViewError::Input(e.to_string()))?;
        let mut frames: Vec<&crate::take::Frame3D> = take.frames.iter().collect();
        frames.sort_by_key(|f| f.tick);
        let mut tracks: Vec<u32> = frames.iter().flat_map(|f| f.points.iter().map(|p| p.track)).collect();
        tracks.sort_unstable();
        tracks.dedup();
        let out = frames
            .iter()
            .map(|f| {
                let mut row = vec![None; tracks.len()];
                for p in &f.points {
                    if let Ok(k) = tracks.binary_search(&p.track) {
                        row[k] = Some(Point3::new(p.position_m[0], p.position_m[1], p.position_m[2]));
                    }
                }
                row
            })
            .collect();
        return Ok(Motion {
            rate_hz: take.meta.frame_rate_hz,
            frames: out,
            bones: Vec::new(),
            cameras: take.calibration.cameras,
        });
    }
    let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).unwrap_or_default();
    match ext.as_str() {
        "c3d" => {
            let bytes = std::fs::read(path).map_err(|e| ViewError::Input(format!("cannot read {name}: {e}")))?;
            let f = c3d::read_c3d(&bytes).map_err(|e| ViewError::Input(format!("{name}: {e}")))?;
            // An unknown unit is drawn as millimetres (the C3D default).
            let scale = f.metres_per_unit().unwrap_or(1e-3);
            let frames = f
                .frames
                .iter()
                .map(|row| {
                    row.iter()
                        .map(|p| {
                            p.as_ref().map(|s| {
                                Point3::new(
                                    f64::from(s.xyz[0]) * scale,
                                    f64::from(s.xyz[1]) * scale,
                                    f64::from(s.xyz[2]) * scale,
                                )
                            })
                        })
                        .collect()
                })
                .collect();
            Ok(Motion { rate_hz: f64::from(f.point_rate_hz), frames, ..Motion::default() })
        }
        "bvh" => {
            let b = bvh::read_bvh(&read_text(path)?).map_err(|e| ViewError::Input(format!("{name}: {e}")))?;
            let n = b.joints.len();
            let mut bones: Vec<(usize, usize)> =
                b.joints.iter().enumerate().filter_map(|(j, joint)| Some((joint.parent?, j))).collect();
            let mut k = n;
            for (j, joint) in b.joints.iter().enumerate() {
                if joint.end_site.is_some() {
                    bones.push((j, k));
                    k += 1;
                }
            }
            let count = b.frames.len().max(1);
            // BVH has no unit; the figure is fitted to the image, so any scale draws the same.
            let frames = (0..count)
                .map(|f| bvh::joint_world_positions(&b, f).into_iter().map(|p| Some(y_up_to_z_up(p, 1.0))).collect())
                .collect();
            let rate = if b.frame_time_s > 0.0 { 1.0 / b.frame_time_s } else { 30.0 };
            Ok(Motion { rate_hz: rate, frames, bones, cameras: Vec::new() })
        }
        "amc" | "asf" => {
            let (asf_path, amc_path) = if ext == "asf" {
                (path.to_path_buf(), None)
            } else {
                (asf.map(Path::to_path_buf).map_or_else(|| find_asf(path), Ok)?, Some(path.to_path_buf()))
            };
            let skel = asf_amc::read_asf(&read_text(&asf_path)?)
                .map_err(|e| ViewError::Input(format!("{}: {e}", asf_path.display())))?;
            let amc = match &amc_path {
                Some(p) => {
                    asf_amc::read_amc(&read_text(p)?).map_err(|e| ViewError::Input(format!("{}: {e}", p.display())))?
                }
                None => asf_amc::Amc {
                    fully_specified: false,
                    degrees: true,
                    frames: vec![asf_amc::AmcFrame { number: 1, values: Vec::new() }],
                },
            };
            let scale = skel.metres_per_unit();
            let bones = skel.bones.iter().enumerate().map(|(i, b)| (b.parent.map_or(0, |p| p + 1), i + 1)).collect();
            let frames = amc
                .frames
                .iter()
                .map(|fr| {
                    asf_amc::bone_world_positions_with(&skel, fr, amc.degrees)
                        .into_iter()
                        .map(|p| p.iter().all(|v| v.is_finite()).then(|| y_up_to_z_up(p, scale)))
                        .collect()
                })
                .collect();
            // Acclaim files carry no rate; the CMU captures are 120 Hz.
            Ok(Motion { rate_hz: 120.0, frames, bones, cameras: Vec::new() })
        }
        other => {
            Err(ViewError::Input(format!("{name}: cannot view `.{other}` files (C3D, BVH, ASF, AMC or a take folder)")))
        }
    }
}

/// The `.asf` beside an `.amc` (see [`crate::motion_io::find_asf`]).
fn find_asf(amc: &Path) -> Result<PathBuf, ViewError> {
    crate::motion_io::find_asf(amc).map_err(ViewError::Input)
}

/// Parse `A:B` (frame indices from 0, B exclusive; either side may be empty).
pub fn parse_frames(s: &str, count: usize) -> Result<(usize, usize), ViewError> {
    let bad = || ViewError::Usage(format!("--frames `{s}` is not A:B (frame indices from 0, end exclusive)"));
    let (a, b) = s.split_once(':').ok_or_else(bad)?;
    let a: usize = if a.trim().is_empty() { 0 } else { a.trim().parse().map_err(|_| bad())? };
    let b: usize = if b.trim().is_empty() { count } else { b.trim().parse().map_err(|_| bad())? };
    if a >= b || a >= count {
        return Err(ViewError::Usage(format!("--frames {s}: the motion has frames 0..{count}, and A must be below B")));
    }
    Ok((a, b.min(count)))
}

/// How world points reach the screen.
enum Projection {
    /// Orthographic: screen (right, up) = (p . r, p . u).
    Ortho(nalgebra::Vector3<f64>, nalgebra::Vector3<f64>),
    /// Through a camera (pixels, y down).
    Camera(Box<CameraModel>),
}

impl Projection {
    fn of(view: &str, cameras: &[CameraModel]) -> Result<Projection, ViewError> {
        use nalgebra::Vector3;
        Ok(match view {
            "front" => Projection::Ortho(Vector3::x(), Vector3::z()),
            "side" => Projection::Ortho(Vector3::y(), Vector3::z()),
            "top" => Projection::Ortho(Vector3::x(), Vector3::y()),
            name => match cameras.iter().find(|c| c.name == name) {
                Some(c) => Projection::Camera(Box::new(c.clone())),
                None => {
                    let names: Vec<&str> = cameras.iter().map(|c| c.name.as_str()).collect();
                    return Err(ViewError::Usage(format!(
                        "--view {name}: not front, side, top{}",
                        if names.is_empty() {
                            String::new()
                        } else {
                            format!(" or a camera of the take ({})", names.join(", "))
                        }
                    )));
                }
            },
        })
    }

    /// Screen coordinates with y down, before fitting (`None` behind a camera).
    fn apply(&self, p: &Point3<f64>) -> Option<Point2<f64>> {
        match self {
            Projection::Ortho(r, u) => Some(Point2::new(p.coords.dot(r), -p.coords.dot(u))),
            Projection::Camera(c) => c.project(p),
        }
    }
}

/// Maps projected coordinates into a panel.
struct Fit {
    scale: f64,
    offset: (f64, f64),
}

impl Fit {
    fn to_px(&self, q: &Point2<f64>) -> (i64, i64) {
        ((q.x * self.scale + self.offset.0).round() as i64, (q.y * self.scale + self.offset.1).round() as i64)
    }
}

const PANEL: (i64, i64) = (480, 360);
const MARKER: Rgb = [200, 30, 30];
const BONE: Rgb = [40, 70, 160];
const GRID: Rgb = [190, 190, 190];
/// The GIF palette: every colour the figure uses.
const PALETTE: [Rgb; 5] = [WHITE, BLACK, MARKER, BONE, GRID];

/// The floor grid's lines (world), 0.5 m apart, over the motion's footprint plus a margin.
fn grid_lines(frames: &[&Vec<Option<Point3<f64>>>]) -> Vec<(Point3<f64>, Point3<f64>)> {
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in frames.iter().flat_map(|f| f.iter().flatten()) {
        lo = [lo[0].min(p.x), lo[1].min(p.y)];
        hi = [hi[0].max(p.x), hi[1].max(p.y)];
    }
    if !lo[0].is_finite() {
        return Vec::new();
    }
    let step = 0.5;
    let (x0, x1) = ((lo[0] / step).floor() * step - step, (hi[0] / step).ceil() * step + step);
    let (y0, y1) = ((lo[1] / step).floor() * step - step, (hi[1] / step).ceil() * step + step);
    let mut out = Vec::new();
    let mut x = x0;
    while x <= x1 + 1e-9 {
        out.push((Point3::new(x, y0, 0.0), Point3::new(x, y1, 0.0)));
        x += step;
    }
    let mut y = y0;
    while y <= y1 + 1e-9 {
        out.push((Point3::new(x0, y, 0.0), Point3::new(x1, y, 0.0)));
        y += step;
    }
    out
}

/// What `mocap view` drew.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ViewSummary {
    /// Frames drawn.
    pub frames_drawn: usize,
    /// First and last (exclusive) frame of the range.
    pub range: [usize; 2],
    /// Output size, px.
    pub width: u32,
    /// Output height, px.
    pub height: u32,
}

/// `mocap view`.
pub fn view(
    input: &Path,
    out: &Path,
    frames: Option<&str>,
    view: &str,
    asf: Option<&Path>,
) -> Result<ViewSummary, ViewError> {
    let motion = load(input, asf)?;
    if motion.frames.is_empty() {
        return Err(ViewError::Input(format!("{}: no frames to draw", input.display())));
    }
    let (a, b) = match frames {
        Some(s) => parse_frames(s, motion.frames.len())?,
        None => (0, motion.frames.len()),
    };
    let projection = Projection::of(view, &motion.cameras)?;
    let gif = match out.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
        Some("gif") => true,
        Some("png") => false,
        _ => {
            return Err(ViewError::Usage(format!(
                "--out {}: give a .gif (animation) or .png (frame or strip)",
                out.display()
            )))
        }
    };
    let chosen: Vec<usize> = if gif {
        let step = (motion.rate_hz / 25.0).floor().max(1.0) as usize;
        (a..b).step_by(step).collect()
    } else if b - a <= 1 {
        vec![a]
    } else {
        let n = (b - a).min(8);
        (0..n).map(|k| a + k * (b - a - 1) / (n - 1).max(1)).collect()
    };
    let rows: Vec<&Vec<Option<Point3<f64>>>> = chosen.iter().filter_map(|&f| motion.frames.get(f)).collect();
    let grid = grid_lines(&rows);
    // One fit for all frames (the figure moves across a still floor), from the figure and the grid.
    let mut pts: Vec<Point2<f64>> =
        rows.iter().flat_map(|r| r.iter().flatten()).filter_map(|p| projection.apply(p)).collect();
    if let Projection::Camera(c) = &projection {
        pts.push(Point2::new(0.0, 0.0));
        pts.push(Point2::new(f64::from(c.width), f64::from(c.height)));
    } else {
        pts.extend(grid.iter().flat_map(|(p, q)| [projection.apply(p), projection.apply(q)]).flatten());
    }
    let fit = fit_panel(&pts);
    let draw = |f: usize| -> Canvas {
        let mut c = Canvas::new(PANEL.0 as u32, PANEL.1 as u32, WHITE);
        for (p, q) in &grid {
            draw_segment(&mut c, &projection, &fit, p, q, GRID);
        }
        let row = &motion.frames[f];
        for &(i, j) in &motion.bones {
            if let (Some(Some(p)), Some(Some(q))) = (row.get(i), row.get(j)) {
                draw_segment(&mut c, &projection, &fit, p, q, BONE);
            }
        }
        for p in row.iter().flatten() {
            if let Some(s) = projection.apply(p) {
                let (x, y) = fit.to_px(&s);
                c.fill_rect(x - 2, y - 2, x + 3, y + 3, MARKER);
            }
        }
        c.text(6, 6, &format!("FRAME {f}  {view}"), 1, BLACK);
        c
    };
    if gif {
        let canvases: Vec<Canvas> = chosen.iter().map(|&f| draw(f)).collect();
        // Play in real time: the range's duration spread over the frames drawn, in centiseconds.
        let delay_cs =
            (100.0 * (b - a) as f64 / motion.rate_hz.max(1e-9) / chosen.len() as f64).round().clamp(2.0, 100.0) as u16;
        let bytes = encode_gif(&canvases, delay_cs)
            .map_err(|detail| ViewError::Write { path: out.display().to_string(), detail })?;
        std::fs::write(out, bytes)
            .map_err(|e| ViewError::Write { path: out.display().to_string(), detail: e.to_string() })?;
        Ok(ViewSummary { frames_drawn: chosen.len(), range: [a, b], width: PANEL.0 as u32, height: PANEL.1 as u32 })
    } else {
        let mut strip = Canvas::new((PANEL.0 * chosen.len() as i64) as u32, PANEL.1 as u32, WHITE);
        for (k, &f) in chosen.iter().enumerate() {
            let panel = draw(f);
            for y in 0..panel.height {
                for x in 0..panel.width {
                    if let Some(px) = panel.get(x, y) {
                        strip.put(k as i64 * PANEL.0 + i64::from(x), i64::from(y), px);
                    }
                }
            }
        }
        strip.save_png(out).map_err(|detail| ViewError::Write { path: out.display().to_string(), detail })?;
        Ok(ViewSummary { frames_drawn: chosen.len(), range: [a, b], width: strip.width, height: strip.height })
    }
}

fn fit_panel(pts: &[Point2<f64>]) -> Fit {
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in pts.iter().filter(|p| p.x.is_finite() && p.y.is_finite()) {
        lo = [lo[0].min(p.x), lo[1].min(p.y)];
        hi = [hi[0].max(p.x), hi[1].max(p.y)];
    }
    if !lo[0].is_finite() {
        return Fit { scale: 1.0, offset: (0.0, 0.0) };
    }
    let margin = 20.0;
    let (w, h) = ((hi[0] - lo[0]).max(1e-9), (hi[1] - lo[1]).max(1e-9));
    let scale = ((PANEL.0 as f64 - 2.0 * margin) / w).min((PANEL.1 as f64 - 2.0 * margin - 10.0) / h);
    let offset = (
        PANEL.0 as f64 / 2.0 - scale * (lo[0] + hi[0]) / 2.0,
        (PANEL.1 as f64 + 10.0) / 2.0 - scale * (lo[1] + hi[1]) / 2.0,
    );
    Fit { scale, offset }
}

fn draw_segment(c: &mut Canvas, proj: &Projection, fit: &Fit, p: &Point3<f64>, q: &Point3<f64>, colour: Rgb) {
    // Through a camera, straight world lines are drawn in short pieces (lens distortion bends them).
    let pieces = if matches!(proj, Projection::Camera(_)) { 16 } else { 1 };
    for k in 0..pieces {
        let (s, t) = (k as f64 / pieces as f64, (k + 1) as f64 / pieces as f64);
        let (a, b) = (p + (q - p) * s, p + (q - p) * t);
        if let (Some(a), Some(b)) = (proj.apply(&a), proj.apply(&b)) {
            let (a, b) = (fit.to_px(&a), fit.to_px(&b));
            let far = |v: (i64, i64)| v.0.abs() > 100_000 || v.1.abs() > 100_000;
            if !far(a) && !far(b) {
                c.line(a.0, a.1, b.0, b.1, colour);
            }
        }
    }
}

/// Encode canvases drawn only in [`PALETTE`] colours as an animated GIF (looping).
fn encode_gif(frames: &[Canvas], delay_cs: u16) -> Result<Vec<u8>, String> {
    let (w, h) = frames.first().map(|c| (c.width as u16, c.height as u16)).ok_or("no frames")?;
    let palette: Vec<u8> = PALETTE.iter().flatten().copied().collect();
    let mut out = Vec::new();
    {
        let mut enc = gif::Encoder::new(&mut out, w, h, &palette).map_err(|e| e.to_string())?;
        enc.set_repeat(gif::Repeat::Infinite).map_err(|e| e.to_string())?;
        for c in frames {
            let mut idx = Vec::with_capacity(w as usize * h as usize);
            for y in 0..c.height {
                for x in 0..c.width {
                    let px = c.get(x, y).unwrap_or(WHITE);
                    idx.push(PALETTE.iter().position(|p| *p == px).unwrap_or(1) as u8);
                }
            }
            let mut frame = gif::Frame::from_indexed_pixels(w, h, idx, None);
            frame.delay = delay_cs;
            enc.write_frame(&frame).map_err(|e| e.to_string())?;
        }
    }
    Ok(out)
}
