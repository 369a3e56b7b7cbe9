//! `mocap edit bands|warp`: motion signal processing and motion warping of a skeleton motion
//! (`mocap_engine::motion::{bands, warp}`).
//!
//! ```text
//! mocap edit bands IN.bvh --gains G0,G1,... OUT.bvh [--bands N] [--boundary point-reflect|reflect|hold] [--json]
//! mocap edit warp IN.bvh [--key JOINT.CHANNEL@FRAME=VALUE[:scale]]... [--scale-key JOINT.CHANNEL@FRAME=VALUE]...
//!                        [--time FRAME=NEWFRAME]... [--fade SECONDS | --hold] [--json] OUT.bvh
//! ```
//!
//! Gains are per band, finest first; the last band is the DC (gains left out are 1). Key frames are
//! frames of the output (after the time warp); CHANNEL is a BVH channel name (`Xrotation`,
//! `Yposition`, ...); a key is an offset key unless it ends in `:scale` or is given with `--scale-key`.
//! Bad values exit 1 with one line `mocap: error: ...`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use mocap_engine::formats::bvh::{Bvh, Channel};
use mocap_engine::motion::bands::{self, BandsOptions, Boundary};
use mocap_engine::motion::warp::{self, KeyConstraint, KeyKind, Outside, TimeConstraint, WarpOptions};

use crate::motion_io::{read_motion, write_motion};

/// Default fade of the value warp outside the keys, seconds.
const DEFAULT_FADE_S: f64 = 0.5;

/// `mocap edit` subcommands.
#[derive(clap::Subcommand)]
pub enum EditCmd {
    /// Motion signal processing (Bruderlin and Williams): split every DOF into frequency bands,
    /// weight them by gains, sum them back.
    Bands {
        /// Input motion.
        input: PathBuf,
        /// Gains G0,G1,... (band 0 is the finest, the last band the DC; missing gains are 1).
        #[arg(long, value_name = "G0,G1,...", allow_hyphen_values = true)]
        gains: String,
        /// Output motion.
        output: PathBuf,
        /// Number of bands, the DC included (default: as many as the clip's length allows).
        #[arg(long, value_name = "N")]
        bands: Option<String>,
        /// How signals are extended past the clip's ends: point-reflect (default), reflect, hold.
        #[arg(long, value_name = "MODE", default_value = "point-reflect")]
        boundary: String,
        /// Print a JSON report (bands, per band energy before/after) on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Motion warping (Witkin and Popovic): meet key frames and time constraints.
    Warp {
        /// Input motion.
        input: PathBuf,
        /// Output motion.
        output: PathBuf,
        /// Key constraint JOINT.CHANNEL@FRAME=VALUE (FRAME on the output's time line; add `:scale`
        /// for a scale key). Repeat for more keys.
        #[arg(long = "key", value_name = "JOINT.CHANNEL@FRAME=VALUE", allow_hyphen_values = true)]
        keys: Vec<String>,
        /// Scale key constraint JOINT.CHANNEL@FRAME=VALUE. Repeat for more.
        #[arg(long = "scale-key", value_name = "JOINT.CHANNEL@FRAME=VALUE", allow_hyphen_values = true)]
        scale_keys: Vec<String>,
        /// Time constraint FRAME=NEWFRAME: input frame FRAME is shown at output frame NEWFRAME.
        /// Repeat for more.
        #[arg(long = "time", value_name = "FRAME=NEWFRAME")]
        times: Vec<String>,
        /// Seconds over which a channel's change eases back to the original before its first and
        /// after its last key (default 0.5).
        #[arg(long, value_name = "SECONDS", conflicts_with = "hold", allow_hyphen_values = true)]
        fade: Option<String>,
        /// Keep the first/last key's change to the clip's ends instead of fading it.
        #[arg(long)]
        hold: bool,
        /// Print a JSON report (constraints, residuals, output frames) on stdout.
        #[arg(long)]
        json: bool,
    },
}

/// Run one `mocap edit` subcommand.
pub fn run(cmd: EditCmd) -> ExitCode {
    let result = match cmd {
        EditCmd::Bands { input, gains, output, bands, boundary, json } => {
            run_bands(&input, &gains, &output, bands.as_deref(), &boundary, json)
        }
        EditCmd::Warp { input, output, keys, scale_keys, times, fade, hold, json } => {
            run_warp(&input, &output, &keys, &scale_keys, &times, fade.as_deref(), hold, json)
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("mocap: error: {}", e.replace('\n', " "));
            ExitCode::from(1)
        }
    }
}

fn read(input: &Path) -> Result<Bvh, String> {
    let bvh = read_motion(input)?;
    if bvh.frames.is_empty() {
        return Err(format!("{}: the motion has no frames: nothing to edit", input.display()));
    }
    Ok(bvh)
}

/// A progress callback that prints `mocap: WHAT: P %` on stderr at most once a second (the first
/// line after a second has passed, so short runs print nothing).
pub(crate) fn progress_line(what: &'static str) -> impl FnMut(usize, usize) {
    let start = Instant::now();
    let mut last = start;
    move |done, total| {
        let now = Instant::now();
        if now.duration_since(last).as_secs_f64() >= 1.0 && total > 0 {
            last = now;
            eprintln!(
                "mocap: {what}: {:.0} % ({:.1} s)",
                100.0 * done as f64 / total as f64,
                (now - start).as_secs_f64()
            );
        }
    }
}

/// Progress on stderr when a step took more than a second.
fn took(what: &str, start: Instant) {
    let s = start.elapsed().as_secs_f64();
    if s > 1.0 {
        eprintln!("mocap: {what} in {s:.1} s");
    }
}

fn run_bands(
    input: &Path,
    gains: &str,
    output: &Path,
    bands: Option<&str>,
    boundary: &str,
    json: bool,
) -> Result<(), String> {
    let gains = bands::parse_gains(gains)?;
    let boundary = Boundary::parse(boundary)
        .ok_or_else(|| format!("--boundary `{boundary}`: use point-reflect, reflect or hold"))?;
    let bands = match bands {
        None => None,
        Some(t) => Some(
            t.trim()
                .parse::<usize>()
                .ok()
                .filter(|&n| n >= 1)
                .ok_or_else(|| format!("--bands `{t}`: give a whole number of bands, at least 1"))?,
        ),
    };
    let start = Instant::now();
    let bvh = read(input)?;
    took("read the input", start);
    let start = Instant::now();
    let (out, report) =
        bands::apply_with_progress(&bvh, &BandsOptions { gains, bands, boundary }, &mut progress_line("filtering"))
            .map_err(|e| format!("{}: {e}", input.display()))?;
    took("filtered", start);
    write_motion(output, &out)?;
    if json {
        let text = serde_json::to_string_pretty(&report).map_err(|e| format!("cannot encode the report: {e}"))?;
        println!("{text}");
    } else {
        let gains: Vec<String> = report.energy.iter().map(|e| format!("{}", e.gain)).collect();
        println!(
            "filtered {} frames in {} bands (gains {}; {} joints in the exponential map, {} as Euler channels) -> {}",
            report.frames,
            report.bands,
            gains.join(","),
            report.exp_map_joints.len(),
            report.euler_joints.len(),
            output.display()
        );
    }
    Ok(())
}

/// Parse `JOINT.CHANNEL@FRAME=VALUE[:scale|:offset]` against the hierarchy.
fn parse_key(bvh: &Bvh, text: &str, default: KeyKind) -> Result<KeyConstraint, String> {
    let usage = "give JOINT.CHANNEL@FRAME=VALUE, e.g. Hips.Yposition@120=85.5 or LeftKnee.Xrotation@40=30:scale";
    let (body, kind) = if let Some(b) = text.strip_suffix(":scale") {
        (b, KeyKind::Scale)
    } else if let Some(b) = text.strip_suffix(":offset") {
        (b, KeyKind::Offset)
    } else {
        (text, default)
    };
    let (target, at) = body.rsplit_once('@').ok_or_else(|| format!("key `{text}`: no `@FRAME`; {usage}"))?;
    let (joint_name, channel_name) =
        target.rsplit_once('.').ok_or_else(|| format!("key `{text}`: no `.CHANNEL` after the joint; {usage}"))?;
    let (frame, value) = at.split_once('=').ok_or_else(|| format!("key `{text}`: no `=VALUE`; {usage}"))?;
    let joint = bvh.joint_index(joint_name).ok_or_else(|| {
        let names: Vec<&str> = bvh.joints.iter().take(8).map(|j| j.name.as_str()).collect();
        let more = if bvh.joints.len() > 8 { ", ..." } else { "" };
        format!("key `{text}`: no joint `{joint_name}` in the motion (joints: {}{more})", names.join(", "))
    })?;
    let channel = Channel::from_name(channel_name).ok_or_else(|| {
        format!(
            "key `{text}`: `{channel_name}` is not a BVH channel (Xposition, Yposition, Zposition, Xrotation, \
             Yrotation, Zrotation)"
        )
    })?;
    let frame: usize = frame
        .trim()
        .parse()
        .map_err(|_| format!("key `{text}`: frame `{frame}` must be a whole number from 0 (output frames)"))?;
    let value: f64 = value
        .trim()
        .parse()
        .ok()
        .filter(|v: &f64| v.is_finite())
        .ok_or_else(|| format!("key `{text}`: value `{value}` must be a finite number"))?;
    Ok(KeyConstraint { joint, channel, frame, value, kind })
}

/// Parse `FRAME=NEWFRAME`.
fn parse_time(text: &str) -> Result<TimeConstraint, String> {
    let bad = || format!("time constraint `{text}`: give FRAME=NEWFRAME, whole frames from 0 (e.g. --time 100=150)");
    let (a, b) = text.split_once('=').ok_or_else(bad)?;
    let from: usize = a.trim().parse().map_err(|_| bad())?;
    let to: usize = b.trim().parse().map_err(|_| bad())?;
    Ok(TimeConstraint { from: from as f64, to: to as f64 })
}

#[allow(clippy::too_many_arguments)]
fn run_warp(
    input: &Path,
    output: &Path,
    keys: &[String],
    scale_keys: &[String],
    times: &[String],
    fade: Option<&str>,
    hold: bool,
    json: bool,
) -> Result<(), String> {
    let times: Vec<TimeConstraint> = times.iter().map(|t| parse_time(t)).collect::<Result<_, _>>()?;
    let fade_s = match fade {
        None => DEFAULT_FADE_S,
        Some(t) => t
            .trim()
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite() && *v > 0.0)
            .ok_or_else(|| format!("--fade `{t}`: give a positive number of seconds (or --hold)"))?,
    };
    let start = Instant::now();
    let bvh = read(input)?;
    took("read the input", start);
    let mut parsed = Vec::new();
    for k in keys {
        parsed.push(parse_key(&bvh, k, KeyKind::Offset)?);
    }
    for k in scale_keys {
        parsed.push(parse_key(&bvh, k, KeyKind::Scale)?);
    }
    let outside = if hold {
        Outside::Hold
    } else {
        // At least one frame: a clip without a usable frame time gets a one-frame fade.
        let frames = if bvh.frame_time_s > 0.0 { (fade_s / bvh.frame_time_s).max(1.0) } else { 1.0 };
        Outside::Fade { frames }
    };
    let start = Instant::now();
    let (out, report) =
        warp::warp_with_progress(&bvh, &WarpOptions { times, keys: parsed, outside }, &mut progress_line("resampling"))
            .map_err(|e| format!("{}: {e}", input.display()))?;
    took("warped", start);
    write_motion(output, &out)?;
    if json {
        let text = serde_json::to_string_pretty(&serde_json::json!({
            "input_frames": report.input_frames,
            "output_frames": report.output_frames,
            "outside": outside,
            "report": report,
        }))
        .map_err(|e| format!("cannot encode the report: {e}"))?;
        println!("{text}");
    } else {
        println!(
            "warped {} frames to {} ({} time constraints, {} keys; largest residual {:.1e}) -> {}",
            report.input_frames,
            report.output_frames,
            report.times.len(),
            report.keys.len(),
            report.max_residual,
            output.display()
        );
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use mocap_engine::formats::bvh::read_bvh;

    const TINY: &str = "HIERARCHY\nROOT Hips\n{\n\tOFFSET 0 0 0\n\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n\tJOINT mixamorig:Left.Arm\n\t{\n\t\tOFFSET 10 0 0\n\t\tCHANNELS 3 Zrotation Xrotation Yrotation\n\t\tEnd Site\n\t\t{\n\t\t\tOFFSET 0 5 0\n\t\t}\n\t}\n}\nMOTION\nFrames: 2\nFrame Time: 0.1\n0 0 0 0 0 0 0 0 0\n1 0 0 0 0 0 0 0 0\n";

    #[test]
    fn keys_parse_with_odd_joint_names() {
        let bvh = read_bvh(TINY).unwrap();
        let k = parse_key(&bvh, "mixamorig:Left.Arm.Xrotation@1=-30.5", KeyKind::Offset).unwrap();
        assert_eq!((k.joint, k.channel, k.frame, k.value, k.kind), (1, Channel::Xrotation, 1, -30.5, KeyKind::Offset));
        let k = parse_key(&bvh, "Hips.Yposition@0=2:scale", KeyKind::Offset).unwrap();
        assert_eq!(k.kind, KeyKind::Scale);
        let k = parse_key(&bvh, "Hips.Yposition@0=2", KeyKind::Scale).unwrap();
        assert_eq!(k.kind, KeyKind::Scale);
        for (bad, what) in [
            ("Nope.Xrotation@1=2", "no joint `Nope`"),
            ("Hips.Wrotation@1=2", "not a BVH channel"),
            ("Hips.Xrotation@x=2", "frame `x`"),
            ("Hips.Xrotation@-1=2", "frame `-1`"),
            ("Hips.Xrotation@1=nan", "value `nan`"),
            ("Hips.Xrotation=2", "no `@FRAME`"),
            ("HipsXrotation@1=2", "no `.CHANNEL`"),
            ("Hips.Xrotation@1", "no `=VALUE`"),
        ] {
            let e = parse_key(&bvh, bad, KeyKind::Offset).unwrap_err();
            assert!(e.contains(what), "{bad}: {e}");
        }
        assert_eq!(parse_time("3=7").unwrap(), TimeConstraint { from: 3.0, to: 7.0 });
        assert!(parse_time("3").is_err());
        assert!(parse_time("3=-1").is_err());
        assert!(parse_time("a=1").is_err());
    }
}
