//! `mocap blend` and `mocap graph build|walk`: blending clips and motion graphs
//! (`mocap_engine::motion::{metric, blend, graph}`).
//!
//! Lengths on the command line and in the files (thresholds, path CSVs) are in the clips' own length
//! unit (cm for the Bandai files, the CMU cgspeed files' unit for those): nothing is rescaled.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use mocap_engine::formats::bvh::Bvh;
use mocap_engine::motion::blend::{
    blend, check_seam, max_frame_step, max_limits, max_velocity_change, BlendMetric, BlendOptions,
};
use mocap_engine::motion::graph::{
    build_graph, walk, FloorPath, GraphOptions, MotionGraph, Progress, WalkOptions, GRAPH_FORMAT,
};

use crate::motion_io::{read_motion, write_atomically, write_motion};

/// The transition search's metric, as spelled on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MetricArg {
    /// Point clouds with optimal 2D alignment (Kovar and Gleicher).
    PointCloud,
    /// Sum of absolute DOF differences over the window (the seed's).
    Dof,
}

/// `mocap blend A B [--window FRAMES] OUT`.
#[derive(clap::Args)]
pub struct BlendArgs {
    /// The first clip.
    pub a: PathBuf,
    /// The second clip.
    pub b: PathBuf,
    /// Output motion.
    pub output: PathBuf,
    /// Blend window, frames (default: a third of a second of the clips' frames, at least 15).
    #[arg(long, value_name = "FRAMES")]
    pub window: Option<usize>,
    /// Which dissimilarity picks the transition point.
    #[arg(long, value_enum, default_value = "point-cloud")]
    pub metric: MetricArg,
    /// Fraction of A's end and of B's start searched (0 < F <= 1).
    #[arg(long, value_name = "F", default_value_t = 0.5)]
    pub search: f64,
    /// Print a JSON report on stdout (transition frames, dissimilarity, seam velocity check).
    #[arg(long)]
    pub json: bool,
}

/// `mocap graph` subcommands.
#[derive(clap::Subcommand)]
pub enum GraphCmd {
    /// Build a motion graph from clips of one skeleton.
    Build {
        /// The clips.
        #[arg(required = true)]
        clips: Vec<PathBuf>,
        /// Output graph (JSON).
        #[arg(long, value_name = "GRAPH.json")]
        out: PathBuf,
        /// Largest RMS point distance of a transition, in the clips' length unit (default: 3% of the
        /// skeleton's height in its first frame).
        #[arg(long, value_name = "DISTANCE")]
        threshold: Option<f64>,
        /// Window (and blend) length, frames (default: a third of a second, at least 15).
        #[arg(long, value_name = "FRAMES")]
        window: Option<usize>,
        /// Coarse grid step, frames (default: window / 5).
        #[arg(long, value_name = "FRAMES")]
        coarse_step: Option<usize>,
        /// Coarse threshold = margin x threshold.
        #[arg(long, default_value_t = 2.0)]
        margin: f64,
        /// Threads for the transition search (1 or 2).
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Print the build counts as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Walk a motion graph along a path on the floor.
    Walk {
        /// The graph (from `mocap graph build`).
        graph: PathBuf,
        /// The path: CSV with a header line and `x,z` rows, in the clips' length unit.
        #[arg(long, value_name = "PATH.csv")]
        path: PathBuf,
        /// Output motion.
        output: PathBuf,
        /// Search horizon, frames (default: 2 s).
        #[arg(long, value_name = "FRAMES")]
        horizon: Option<usize>,
        /// Print the walk report as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
}

fn fail(msg: impl std::fmt::Display) -> ExitCode {
    eprintln!("mocap: error: {msg}");
    ExitCode::from(1)
}

/// Fewest frames a default window has: at 30 Hz a third of a second is 10 frames, too few for the
/// blend weight to smooth a seam (the Bandai walk's worst joint changes velocity at the seam by 1.07
/// times its own largest change in the clip with 10 frames, 1.00 with 15).
const MIN_DEFAULT_WINDOW: f64 = 15.0;

/// A third of a second of frames (Kovar and Gleicher's transition length), at least
/// [`MIN_DEFAULT_WINDOW`].
fn default_window(bvh: &Bvh) -> usize {
    ((1.0 / 3.0) / bvh.frame_time_s.max(1e-6)).round().max(MIN_DEFAULT_WINDOW) as usize
}

fn print_json(value: &serde_json::Value) {
    match serde_json::to_string_pretty(value) {
        Ok(s) => println!("{s}"),
        Err(e) => eprintln!("mocap: warning: cannot print the report: {e}"),
    }
}

/// Run `mocap blend`.
pub fn run_blend(args: BlendArgs) -> ExitCode {
    match blend_command(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => fail(e),
    }
}

fn blend_command(args: &BlendArgs) -> Result<(), String> {
    let a = read_motion(&args.a)?;
    let b = read_motion(&args.b)?;
    if a.frames.is_empty() || b.frames.is_empty() {
        return Err("a clip has no frames: both clips need motion to blend".into());
    }
    let window = args.window.unwrap_or_else(|| default_window(&a));
    let mut opts = BlendOptions::new(window);
    opts.metric = match args.metric {
        MetricArg::PointCloud => BlendMetric::PointCloud,
        MetricArg::Dof => BlendMetric::Dof,
    };
    opts.search_fraction = args.search;
    let out = blend(&a, &b, &opts).map_err(|e| e.to_string())?;
    write_motion(&args.output, &out.motion)?;
    // The test: at the seam no point's frame-to-frame velocity change exceeds the clips' own
    // largest frame-to-frame change of that point; the stricter ratio (against the clips' largest
    // velocity change) is reported too.
    let step = max_limits(&max_frame_step(&a), &max_frame_step(&b));
    let seam = check_seam(&out.motion, out.report.seam.clone(), &step);
    let accel = max_limits(&max_velocity_change(&a), &max_velocity_change(&b));
    let strict = check_seam(&out.motion, out.report.seam.clone(), &accel);
    let r = &out.report;
    eprintln!(
        "blend: A frame {} -> B frame {} over {} frames, dissimilarity {:.6} ({:?}), point-cloud RMS {:.4}; seam velocity \
         change {:.3} of the clips' largest step ({}; {:.3} of their largest velocity change); {} frames written to {}",
        r.a_frame,
        r.b_frame,
        r.window,
        r.dissimilarity,
        r.metric,
        r.point_cloud_rms,
        seam.worst_ratio,
        if seam.worst_ratio <= 1.0 { "continuous" } else { "JUMP" },
        strict.worst_ratio,
        out.motion.frames.len(),
        args.output.display()
    );
    if args.json {
        print_json(&serde_json::json!({
            "a_frame": r.a_frame,
            "b_frame": r.b_frame,
            "window": r.window,
            "metric": r.metric,
            "dissimilarity": r.dissimilarity,
            "point_cloud_rms": r.point_cloud_rms,
            "dof_distance": r.dof_distance,
            "transform": r.transform,
            "seam": [r.seam.start, r.seam.end],
            "seam_check": seam,
            "seam_continuous": seam.worst_ratio <= 1.0,
            "seam_check_against_largest_velocity_change": strict,
            "output_frames": out.motion.frames.len(),
        }));
    }
    Ok(())
}

/// Run one `mocap graph` subcommand.
pub fn run_graph(cmd: GraphCmd) -> ExitCode {
    let result = match cmd {
        GraphCmd::Build { clips, out, threshold, window, coarse_step, margin, threads, json } => {
            graph_build(&clips, &out, threshold, window, coarse_step, margin, threads, json)
        }
        GraphCmd::Walk { graph, path, output, horizon, json } => graph_walk(&graph, &path, &output, horizon, json),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => fail(e),
    }
}

/// A progress printer: a line on stderr at most once a second.
struct Ticker {
    start: Instant,
    last: Instant,
}

impl Ticker {
    fn new() -> Ticker {
        let now = Instant::now();
        Ticker { start: now, last: now }
    }

    fn tick(&mut self, p: Progress<'_>) {
        if self.last.elapsed().as_secs_f64() >= 1.0 || p.done == p.total {
            self.last = Instant::now();
            eprintln!("graph: {} {}/{} ({:.1} s)", p.stage, p.done, p.total, self.start.elapsed().as_secs_f64());
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn graph_build(
    clips: &[PathBuf],
    out: &Path,
    threshold: Option<f64>,
    window: Option<usize>,
    coarse_step: Option<usize>,
    margin: f64,
    threads: usize,
    json: bool,
) -> Result<(), String> {
    if !(1..=2).contains(&threads) {
        return Err(format!("--threads must be 1 or 2 (got {threads})"));
    }
    let mut ticker = Ticker::new();
    let mut motions = Vec::with_capacity(clips.len());
    let mut paths = Vec::with_capacity(clips.len());
    for (n, p) in clips.iter().enumerate() {
        let m = read_motion(p)?;
        if m.frames.is_empty() {
            return Err(format!("{}: the clip has no frames", p.display()));
        }
        motions.push(m);
        let abs = std::fs::canonicalize(p).unwrap_or_else(|_| p.clone());
        paths.push(abs.to_string_lossy().into_owned());
        ticker.tick(Progress { stage: "reading clips", done: n + 1, total: clips.len() });
    }
    let first = &motions[0];
    let window = window.unwrap_or_else(|| default_window(first));
    let threshold = match threshold {
        Some(t) => t,
        None => {
            let p = mocap_engine::formats::bvh::joint_world_positions(first, 0);
            let (lo, hi) = p.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), q| (l.min(q[1]), h.max(q[1])));
            0.03 * (hi - lo).max(0.0)
        }
    };
    let mut opts = GraphOptions::new(window, threshold);
    opts.coarse_step = coarse_step.unwrap_or(0);
    opts.margin = margin;
    opts.threads = threads;
    let graph = build_graph(&motions, &paths, &opts, &mut |p| ticker.tick(p)).map_err(|e| e.to_string())?;
    let text = serde_json::to_string(&graph).map_err(|e| format!("cannot encode the graph: {e}"))?;
    write_atomically(out, text.as_bytes())?;
    let s = &graph.stats;
    eprintln!(
        "graph: {} frames in {} clips, window {window}, threshold {threshold:.4}: {} transitions; kept {} nodes, {} edges \
         ({} transitions) in the largest strongly connected component; {:.1} s; written to {}",
        s.frames,
        graph.clips.len(),
        s.transitions,
        s.nodes,
        s.edges,
        s.transition_edges,
        ticker.start.elapsed().as_secs_f64(),
        out.display()
    );
    if s.transition_edges == 0 {
        eprintln!("mocap: warning: no transitions survived: walking needs a larger --threshold or more clips");
    }
    if json {
        print_json(&serde_json::json!({
            "window": graph.window,
            "threshold": graph.threshold,
            "stats": s,
            "seconds": ticker.start.elapsed().as_secs_f64(),
        }));
    }
    Ok(())
}

/// Read a path CSV: a header line, then `x,z` rows (blank lines skipped).
pub fn read_path_csv(path: &Path) -> Result<Vec<[f64; 2]>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let mut points = Vec::new();
    let mut header_seen = false;
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        if !header_seen {
            header_seen = true;
            // The header is the first non-blank line; a numeric first line is a missing header.
            if line.split(',').all(|f| f.trim().parse::<f64>().is_ok()) {
                return Err(format!("{} line {}: expected a header line such as `x,z`", path.display(), n + 1));
            }
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let [x, z] = fields.as_slice() else {
            return Err(format!("{} line {}: expected two values `x,z`, got {:?}", path.display(), n + 1, line));
        };
        let parse = |s: &str| {
            s.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| format!("{} line {}: {s:?} is not a finite number", path.display(), n + 1))
        };
        points.push([parse(x)?, parse(z)?]);
    }
    Ok(points)
}

/// A clip path of the graph, relative paths taken from the graph file's folder.
fn clip_path(graph_file: &Path, clip: &str) -> PathBuf {
    let p = PathBuf::from(clip);
    if p.is_absolute() {
        p
    } else {
        graph_file.parent().unwrap_or(Path::new(".")).join(p)
    }
}

fn graph_walk(
    graph_file: &Path,
    path_csv: &Path,
    output: &Path,
    horizon: Option<usize>,
    json: bool,
) -> Result<(), String> {
    let start = Instant::now();
    let text = std::fs::read_to_string(graph_file).map_err(|e| format!("cannot read {}: {e}", graph_file.display()))?;
    let graph: MotionGraph = serde_json::from_str(&text).map_err(|e| {
        format!("{}: not a motion graph ({e}); make one with `mocap graph build`", graph_file.display())
    })?;
    if graph.format != GRAPH_FORMAT {
        return Err(format!("{}: format {:?}, expected {GRAPH_FORMAT:?}", graph_file.display(), graph.format));
    }
    let path = FloorPath::new(read_path_csv(path_csv)?).map_err(|e| format!("{}: {e}", path_csv.display()))?;
    let mut clips = Vec::with_capacity(graph.clips.len());
    for c in &graph.clips {
        clips.push(read_motion(&clip_path(graph_file, &c.path))?);
    }
    let mut opts = WalkOptions::default();
    if let Some(h) = horizon {
        if h < 2 {
            return Err(format!("--horizon must be at least 2 frames (got {h})"));
        }
        opts.horizon = h;
    }
    let walked = walk(&graph, &clips, &path, &opts).map_err(|e| e.to_string())?;
    write_motion(output, &walked.motion)?;
    let r = &walked.report;
    eprintln!(
        "walk: {} frames, {} transitions, pelvis {:.3} along a {:.3} path, deviation max {:.4} mean {:.4}{}; {:.1} s; \
         written to {}",
        r.frames,
        r.transitions,
        r.travelled,
        r.path_length,
        r.max_deviation,
        r.mean_deviation,
        if r.reached_end { "" } else { " (path end NOT reached)" },
        start.elapsed().as_secs_f64(),
        output.display()
    );
    if json {
        print_json(&serde_json::json!({
            "frames": r.frames,
            "transitions": r.transitions,
            "path_length": r.path_length,
            "travelled": r.travelled,
            "max_deviation": r.max_deviation,
            "mean_deviation": r.mean_deviation,
            "reached_end": r.reached_end,
            "seams": r.seams,
        }));
    }
    Ok(())
}
