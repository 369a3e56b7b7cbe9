//! `mocap retarget IN --to CHARACTER OUT`: a motion moved to a character of other proportions
//! (`mocap_engine::motion::retarget`): foot plants kept, nothing below the floor, optional hand targets.
//!
//! The character is a BVH (its OFFSETs and End Sites, matched to the motion's joints by name) or an ASF
//! skeleton (`direction * length` of each bone, see `asf_joint_offsets`). The report gives lengths in
//! the file's unit and in metres: the unit is `--unit-m` when given, else estimated from the skeleton's
//! height (the median over frames of the motion's vertical extent taken as 1.70 m).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use mocap_engine::formats::asf_amc::read_asf;
use mocap_engine::formats::bvh::Bvh;
use mocap_engine::motion::retarget::{
    asf_joint_offsets, character_from_bvh, character_skeleton, retarget, HandTarget, RetargetOptions, RetargetReport,
};
use mocap_engine::motion::rotation::world_positions;

use crate::motion_io::{read_motion, write_motion};

/// Height assumed for the skeleton when the unit is neither given nor known (metres).
const ASSUMED_HEIGHT_M: f64 = 1.70;

/// `mocap retarget` arguments.
#[derive(clap::Args)]
pub struct RetargetArgs {
    /// Input motion.
    pub input: PathBuf,
    /// The character: a BVH or ASF skeleton.
    #[arg(long, value_name = "CHARACTER.bvh|.asf")]
    pub to: PathBuf,
    /// Output motion.
    pub output: PathBuf,
    /// Foot joints (ankle and toe of each leg), comma-separated; found by name when not given.
    #[arg(long, value_name = "NAME,NAME", value_delimiter = ',')]
    pub feet: Option<Vec<String>>,
    /// Floor height (Y up, the file's unit); default: the motion's lowest foot level.
    #[arg(long, value_name = "Y", allow_negative_numbers = true)]
    pub floor: Option<f64>,
    /// A hand (any joint) target: the joint's origin at FRAME (0-based) at x,y,z (the file's unit);
    /// repeatable.
    #[arg(long, value_name = "JOINT@FRAME=x,y,z")]
    pub hand: Vec<String>,
    /// Metres per file unit, for the report (e.g. 0.01 for cm); default: from the skeleton's height.
    #[arg(long, value_name = "M")]
    pub unit_m: Option<f64>,
    /// Constraints are met to this fraction of the character's leg length.
    #[arg(long, default_value_t = 1e-5, value_name = "FRACTION")]
    pub tolerance: f64,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Run `mocap retarget`.
pub fn run(args: RetargetArgs) -> ExitCode {
    match run_inner(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("mocap: error: {e}");
            ExitCode::from(1)
        }
    }
}

/// `JOINT@FRAME=x,y,z`.
fn parse_hand(bvh: &Bvh, text: &str) -> Result<HandTarget, String> {
    let bad = || format!("--hand `{text}`: expected JOINT@FRAME=x,y,z (e.g. LeftWrist@120=10.5,40,3)");
    let (joint, rest) = text.rsplit_once('@').ok_or_else(bad)?;
    let (frame, xyz) = rest.split_once('=').ok_or_else(bad)?;
    let frame: usize = frame.trim().parse().map_err(|_| bad())?;
    let v: Vec<f64> = xyz.split(',').map(|s| s.trim().parse::<f64>()).collect::<Result<_, _>>().map_err(|_| bad())?;
    if v.len() != 3 || v.iter().any(|x| !x.is_finite()) {
        return Err(bad());
    }
    let j = bvh
        .joint_index(joint.trim())
        .ok_or_else(|| format!("--hand `{text}`: no joint `{}` in the motion", joint.trim()))?;
    if frame >= bvh.frames.len() {
        return Err(format!("--hand `{text}`: frame {frame} is past the motion's {} frames", bvh.frames.len()));
    }
    Ok(HandTarget { joint: j, frame, position: [v[0], v[1], v[2]] })
}

/// Metres per unit estimated from the skeleton's height: the median over frames of the vertical extent
/// of all joints and End Sites.
fn unit_from_height(bvh: &Bvh) -> Option<f64> {
    let step = (bvh.frames.len() / 200).max(1);
    let mut extents: Vec<f64> = bvh
        .frames
        .iter()
        .step_by(step)
        .map(|r| {
            let p = world_positions(bvh, r);
            let lo = p.iter().map(|q| q.y).fold(f64::INFINITY, f64::min);
            let hi = p.iter().map(|q| q.y).fold(f64::NEG_INFINITY, f64::max);
            hi - lo
        })
        .filter(|e| e.is_finite() && *e > 0.0)
        .collect();
    extents.sort_by(f64::total_cmp);
    let median = *extents.get(extents.len() / 2)?;
    Some(ASSUMED_HEIGHT_M / median)
}

fn run_inner(args: &RetargetArgs) -> Result<(), String> {
    let started = Instant::now();
    let source = read_motion(&args.input)?;
    if source.frames.is_empty() {
        return Err(format!("{}: the motion has no frames", args.input.display()));
    }
    let ext = args.to.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    let skeleton = match ext.as_str() {
        "asf" => {
            // The lead's ASF -> BVH conversion gives the skeleton an AMC motion converted the same way has
            // (joints named by bone); a motion with other names (a CMU cgspeed BVH) gets the bone vectors
            // by name through `asf_joint_offsets`, which also knows the cgspeed names.
            let converted =
                read_motion(&args.to).and_then(|c| character_from_bvh(&source, &c).map_err(|e| e.to_string()));
            match converted {
                Ok(skeleton) => skeleton,
                Err(_) => {
                    let text = std::fs::read_to_string(&args.to)
                        .map_err(|e| format!("cannot read {}: {e}", args.to.display()))?;
                    let asf = read_asf(&text).map_err(|e| format!("{}: {e}", args.to.display()))?;
                    character_skeleton(&source, &asf_joint_offsets(&asf))
                        .map_err(|e| format!("{}: {e}", args.to.display()))?
                }
            }
        }
        "bvh" => {
            let character = read_motion(&args.to)?;
            character_from_bvh(&source, &character).map_err(|e| format!("{}: {e}", args.to.display()))?
        }
        _ => return Err(format!("--to {}: the character must be .bvh or .asf (got `.{ext}`)", args.to.display())),
    };
    if let Some(u) = args.unit_m {
        if !(u > 0.0 && u.is_finite()) {
            return Err(format!("--unit-m {u}: must be a positive number of metres per file unit"));
        }
    }
    if !(args.tolerance > 0.0 && args.tolerance < 0.1) {
        return Err(format!("--tolerance {}: must be a fraction of the leg length in (0, 0.1)", args.tolerance));
    }
    let hands = args.hand.iter().map(|h| parse_hand(&source, h)).collect::<Result<Vec<_>, _>>()?;
    let options = RetargetOptions {
        feet: args.feet.clone(),
        floor: args.floor,
        hands,
        tolerance: args.tolerance,
        ..RetargetOptions::default()
    };
    let mut progress = |line: &str| eprintln!("mocap: retarget: {line}");
    let (out, report) = retarget(&source, &skeleton, &options, &mut progress).map_err(|e| e.to_string())?;
    write_motion(&args.output, &out)?;
    let (unit_m, unit_from) = match args.unit_m {
        Some(u) => (u, "--unit-m"),
        None => (unit_from_height(&source).unwrap_or(1.0), "skeleton height taken as 1.70 m"),
    };
    let seconds = started.elapsed().as_secs_f64();
    if args.json {
        let json = serde_json::json!({
            "input": args.input.display().to_string(),
            "character": args.to.display().to_string(),
            "output": args.output.display().to_string(),
            "frames": out.frames.len(),
            "unit_m": unit_m,
            "unit_from": unit_from,
            "seconds": seconds,
            "max_slide_m": report.max_slide * unit_m,
            "naive_max_slide_m": report.naive_max_slide * unit_m,
            "max_penetration_m": report.max_penetration * unit_m,
            "naive_max_penetration_m": report.naive_max_penetration * unit_m,
            "report": report,
        });
        println!("{json}");
    } else {
        print_report(&report, unit_m, unit_from, seconds, out.frames.len());
    }
    Ok(())
}

fn print_report(r: &RetargetReport, unit_m: f64, unit_from: &str, seconds: f64, frames: usize) {
    let mm = |v: f64| v * unit_m * 1000.0;
    println!(
        "retargeted {frames} frames in {seconds:.2} s: leg ratio {:.4}, floor {:.4}, unit {unit_m} m ({unit_from})",
        r.leg_ratio, r.floor
    );
    println!("feet: {}", r.feet.join(", "));
    for c in &r.contacts {
        println!(
            "  contact {:<16} frames {:>5}..{:<5} slide {:.4} mm (naive {:.2} mm, source {:.2} mm)",
            c.point,
            c.start,
            c.end,
            mm(c.slide),
            mm(c.naive_slide),
            mm(c.source_slide)
        );
    }
    println!(
        "largest foot slide {:.4} mm (naive {:.2} mm); deepest below the floor {:.4} mm (naive {:.2} mm)",
        mm(r.max_slide),
        mm(r.naive_max_slide),
        mm(r.max_penetration),
        mm(r.naive_max_penetration)
    );
    for (i, e) in r.hand_errors.iter().enumerate() {
        println!("hand target {i}: error {:.4} mm", mm(*e));
    }
    println!(
        "deviation from the source: rotations RMS {:.3} deg (max {:.3}), root RMS {:.3} mm (max {:.3})",
        r.rms_rotation_change_deg,
        r.max_rotation_change_deg,
        mm(r.rms_root_change),
        mm(r.max_root_change)
    );
}
