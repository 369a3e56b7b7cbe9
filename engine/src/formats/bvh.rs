//! BVH (Biovision Hierarchy) motion files: a reader, a writer and forward kinematics.
//!
//! # Format
//!
//! ```text
//! HIERARCHY
//! ROOT Hips
//! {
//!     OFFSET 0 0 0
//!     CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
//!     JOINT Chest
//!     {
//!         OFFSET 0 5.21 0
//!         CHANNELS 3 Zrotation Xrotation Yrotation
//!         End Site
//!         {
//!             OFFSET 0 3.87 0
//!         }
//!     }
//! }
//! MOTION
//! Frames: 2
//! Frame Time: 0.033333
//! 0 0 0 0 0 0 0 0 0
//! ...
//! ```
//!
//! Each data line holds one frame: every joint's channels, joints in file (depth-first) order, each
//! joint's channels in the order its `CHANNELS` line lists them.
//!
//! # What the reader accepts
//!
//! Any whitespace (spaces, tabs, trailing spaces, CRLF line ends), blank lines anywhere, several
//! `ROOT`s, any channel order per joint, position channels on any joint (6-channel non-root joints,
//! as Bandai Namco writes them), at most one `End Site` per joint, and numbers in any form Rust's
//! `f64` parser takes (`.0083333`, `1e-05`, `-0.00`); non-finite numbers are rejected. Malformed
//! input gives a [`BvhError`] with the 1-based line number, never a panic. Against hostile input the
//! reader accepts at most [`MAX_JOINTS`] joints and 6 channels per joint, and checks that the
//! declared `frames x channels` fits in the input before it stores any frame.
//!
//! # Forward kinematics
//!
//! See [`joint_world_positions`]: each joint's local transform is a translation, the OFFSET with each
//! component that has a position channel *replaced* by that channel's value, followed by the rotation
//! channels composed in the order they are written (`Zrotation Xrotation Yrotation` means
//! `R = Rz * Rx * Ry`, angles in degrees, right-handed), and `world = parent_world * local`.
//!
//! Replacing (rather than adding to) the OFFSET is how bvhio and Blender's importer read position
//! channels, and what files such as the Bandai Namco and LAFAN1/Geno ones are written for: their
//! 6-channel joints carry position channels close to their OFFSETs. Adding would move those joints
//! by up to 441 units. The two readings agree exactly when those OFFSET components are zero, as in
//! the CMU, Mixamo and Biovision files.

use std::io::{self, Write};

use nalgebra::{Rotation3, Vector3};

/// Largest number of joints (`ROOT` and `JOINT` entries) the reader accepts.
pub const MAX_JOINTS: usize = 10_000;
/// Largest number of channels one joint may declare.
pub const MAX_CHANNELS_PER_JOINT: usize = 6;
/// Deepest indentation (tabs) the writer uses; deeper joints are written at this depth.
const MAX_INDENT: usize = 32;
/// Longest excerpt of offending input quoted in an error.
const QUOTE_MAX: usize = 40;

/// One animation channel of a joint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Channel {
    /// Translation along x, in the file's length unit.
    Xposition,
    /// Translation along y.
    Yposition,
    /// Translation along z.
    Zposition,
    /// Rotation about x, degrees.
    Xrotation,
    /// Rotation about y, degrees.
    Yrotation,
    /// Rotation about z, degrees.
    Zrotation,
}

impl Channel {
    /// The name of the channel in a BVH file (`"Xposition"`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Channel::Xposition => "Xposition",
            Channel::Yposition => "Yposition",
            Channel::Zposition => "Zposition",
            Channel::Xrotation => "Xrotation",
            Channel::Yrotation => "Yrotation",
            Channel::Zrotation => "Zrotation",
        }
    }

    /// The channel a BVH name stands for (exact, case-sensitive), if any.
    pub fn from_name(name: &str) -> Option<Self> {
        Some(match name {
            "Xposition" => Channel::Xposition,
            "Yposition" => Channel::Yposition,
            "Zposition" => Channel::Zposition,
            "Xrotation" => Channel::Xrotation,
            "Yrotation" => Channel::Yrotation,
            "Zrotation" => Channel::Zrotation,
            _ => return None,
        })
    }

    /// The axis index (0 = x, 1 = y, 2 = z).
    pub fn axis(self) -> usize {
        match self {
            Channel::Xposition | Channel::Xrotation => 0,
            Channel::Yposition | Channel::Yrotation => 1,
            Channel::Zposition | Channel::Zrotation => 2,
        }
    }

    /// Whether this is a translation channel.
    pub fn is_position(self) -> bool {
        matches!(self, Channel::Xposition | Channel::Yposition | Channel::Zposition)
    }
}

/// One joint of the hierarchy.
#[derive(Debug, Clone, PartialEq)]
pub struct BvhJoint {
    /// Joint name (the rest of the `ROOT`/`JOINT` line; inner whitespace collapsed to one space).
    pub name: String,
    /// Index of the parent in [`Bvh::joints`] (always smaller than this joint's), `None` for a root.
    pub parent: Option<usize>,
    /// `OFFSET` from the parent joint, in the parent's frame.
    pub offset: [f64; 3],
    /// The channels, in file order.
    pub channels: Vec<Channel>,
    /// `End Site` offset, if the joint has one.
    pub end_site: Option<[f64; 3]>,
    /// Index of this joint's first channel in each frame row.
    pub channel_offset: usize,
}

/// A BVH file: the hierarchy and the motion.
#[derive(Debug, Clone, PartialEq)]
pub struct Bvh {
    /// Joints in file (depth-first) order; parents come before their children.
    pub joints: Vec<BvhJoint>,
    /// Seconds per frame (`Frame Time:`).
    pub frame_time_s: f64,
    /// One row per frame: all channels of all joints, in file order.
    pub frames: Vec<Vec<f64>>,
}

impl Bvh {
    /// Total number of channels (the length of every frame row).
    pub fn channel_count(&self) -> usize {
        self.joints.iter().map(|j| j.channels.len()).sum()
    }

    /// Index of the joint with that name, if any.
    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }
}

/// What is wrong with a BVH file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BvhProblem {
    /// The input ended where more was expected.
    #[error("unexpected end of input: expected {0}")]
    UnexpectedEnd(&'static str),
    /// A token other than the one the grammar requires.
    #[error("expected {expected}, found {found:?}")]
    Unexpected {
        /// What the grammar requires here.
        expected: &'static str,
        /// The token found (truncated).
        found: String,
    },
    /// A token that should be a finite number, or a count, is not.
    #[error("bad number {0:?}")]
    BadNumber(String),
    /// A `CHANNELS` entry that is not one of the six channel names.
    #[error("unknown channel {0:?}")]
    UnknownChannel(String),
    /// More joints than [`MAX_JOINTS`].
    #[error("more than {MAX_JOINTS} joints")]
    TooManyJoints,
    /// A `CHANNELS` count above [`MAX_CHANNELS_PER_JOINT`].
    #[error("{0} channels on one joint (at most {MAX_CHANNELS_PER_JOINT})")]
    TooManyChannels(usize),
    /// A joint with two `OFFSET`s, two `CHANNELS` or two `End Site`s, or `CHANNELS` after a child.
    #[error("{0}")]
    Structure(&'static str),
    /// A frame line with the wrong number of values.
    #[error("frame {frame} has {found} values, expected {expected}")]
    FrameWidth {
        /// 0-based frame index.
        frame: usize,
        /// Values on the line.
        found: usize,
        /// Channels in the hierarchy.
        expected: usize,
    },
    /// Fewer or more frame lines than `Frames:` declares.
    #[error("{declared} frames declared, {found} found")]
    FrameCount {
        /// The `Frames:` value.
        declared: usize,
        /// Frame lines present (counting stops at one past the declared count).
        found: usize,
    },
    /// `Frames:` times the channel count cannot fit in the input.
    #[error("{frames} frames of {channels} channels cannot fit in {bytes} bytes")]
    TooManyFrames {
        /// The `Frames:` value.
        frames: usize,
        /// Channels per frame.
        channels: usize,
        /// Input length.
        bytes: usize,
    },
}

/// A malformed BVH file: where (1-based line; the last line for problems found at the end) and what.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("BVH line {line}: {what}")]
pub struct BvhError {
    /// 1-based line number.
    pub line: usize,
    /// The problem.
    pub what: BvhProblem,
}

fn quote(s: &str) -> String {
    s.chars().take(QUOTE_MAX).collect()
}

fn number(tok: &str, line: usize) -> Result<f64, BvhError> {
    match tok.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        _ => Err(BvhError { line, what: BvhProblem::BadNumber(quote(tok)) }),
    }
}

/// Whitespace-separated tokens with their 1-based line numbers.
struct Tokens<'a> {
    lines: std::iter::Enumerate<std::str::Lines<'a>>,
    cur: std::str::SplitWhitespace<'a>,
    line: usize,
}

impl<'a> Tokens<'a> {
    fn new(text: &'a str) -> Self {
        Tokens { lines: text.lines().enumerate(), cur: "".split_whitespace(), line: 0 }
    }

    fn next(&mut self) -> Option<&'a str> {
        loop {
            if let Some(t) = self.cur.next() {
                return Some(t);
            }
            let (i, l) = self.lines.next()?;
            self.line = i + 1;
            self.cur = l.split_whitespace();
        }
    }

    fn err(&self, what: BvhProblem) -> BvhError {
        BvhError { line: self.line.max(1), what }
    }

    fn need(&mut self, expected: &'static str) -> Result<&'a str, BvhError> {
        self.next().ok_or_else(|| self.err(BvhProblem::UnexpectedEnd(expected)))
    }

    fn expect(&mut self, word: &'static str) -> Result<(), BvhError> {
        let t = self.need(word)?;
        if t == word {
            Ok(())
        } else {
            Err(self.err(BvhProblem::Unexpected { expected: word, found: quote(t) }))
        }
    }

    fn number(&mut self) -> Result<f64, BvhError> {
        let t = self.need("a number")?;
        number(t, self.line)
    }

    fn vec3(&mut self) -> Result<[f64; 3], BvhError> {
        Ok([self.number()?, self.number()?, self.number()?])
    }

    /// The remaining tokens of the current line.
    fn rest_of_line(&mut self) -> Vec<&'a str> {
        self.cur.by_ref().collect()
    }
}

/// Parse state of a joint whose `{` is open.
struct Open {
    joint: usize,
    has_offset: bool,
    has_channels: bool,
}

/// Reads a BVH file (see the module docs for what is accepted).
///
/// # Errors
///
/// A [`BvhError`] with the line number for anything malformed; the reader never panics.
pub fn read_bvh(text: &str) -> Result<Bvh, BvhError> {
    let mut tk = Tokens::new(text);
    tk.expect("HIERARCHY")?;
    let mut joints: Vec<BvhJoint> = Vec::new();
    let mut stack: Vec<Open> = Vec::new();
    let mut channel_total = 0usize;
    loop {
        let t = tk.need("ROOT, JOINT, OFFSET, CHANNELS, End Site, } or MOTION")?;
        match t {
            "ROOT" | "JOINT" => {
                if (t == "ROOT") != stack.is_empty() {
                    let expected = if stack.is_empty() { "ROOT or MOTION" } else { "JOINT" };
                    return Err(tk.err(BvhProblem::Unexpected { expected, found: t.into() }));
                }
                if joints.len() >= MAX_JOINTS {
                    return Err(tk.err(BvhProblem::TooManyJoints));
                }
                let mut words = tk.rest_of_line();
                let brace_on_line = words.last() == Some(&"{");
                if brace_on_line {
                    words.pop();
                }
                if words.is_empty() {
                    return Err(tk.err(BvhProblem::UnexpectedEnd("a joint name")));
                }
                if words.last() == Some(&"{") {
                    return Err(tk.err(BvhProblem::Structure("a joint name ending in a second {")));
                }
                if !brace_on_line {
                    tk.expect("{")?;
                }
                joints.push(BvhJoint {
                    name: words.join(" "),
                    parent: stack.last().map(|o| o.joint),
                    offset: [0.0; 3],
                    channels: Vec::new(),
                    end_site: None,
                    channel_offset: channel_total,
                });
                stack.push(Open { joint: joints.len() - 1, has_offset: false, has_channels: false });
            }
            "OFFSET" => {
                let Some(open) = stack.last_mut() else {
                    return Err(tk.err(BvhProblem::Unexpected { expected: "ROOT or MOTION", found: t.into() }));
                };
                if open.has_offset {
                    return Err(tk.err(BvhProblem::Structure("a second OFFSET in one joint")));
                }
                open.has_offset = true;
                let joint = open.joint;
                let v = tk.vec3()?;
                if let Some(j) = joints.get_mut(joint) {
                    j.offset = v;
                }
            }
            "CHANNELS" => {
                let Some(open) = stack.last_mut() else {
                    return Err(tk.err(BvhProblem::Unexpected { expected: "ROOT or MOTION", found: t.into() }));
                };
                if open.has_channels {
                    return Err(tk.err(BvhProblem::Structure("a second CHANNELS in one joint")));
                }
                if open.joint + 1 != joints.len() {
                    return Err(tk.err(BvhProblem::Structure("CHANNELS after a child joint")));
                }
                open.has_channels = true;
                let joint = open.joint;
                let n_tok = tk.need("a channel count")?;
                let n: usize = n_tok.parse().map_err(|_| tk.err(BvhProblem::BadNumber(quote(n_tok))))?;
                if n > MAX_CHANNELS_PER_JOINT {
                    return Err(tk.err(BvhProblem::TooManyChannels(n)));
                }
                let mut channels = Vec::with_capacity(n);
                for _ in 0..n {
                    let c = tk.need("a channel name")?;
                    channels.push(Channel::from_name(c).ok_or_else(|| tk.err(BvhProblem::UnknownChannel(quote(c))))?);
                }
                channel_total += n;
                if let Some(j) = joints.get_mut(joint) {
                    j.channels = channels;
                }
            }
            "End" => {
                let Some(open) = stack.last() else {
                    return Err(tk.err(BvhProblem::Unexpected { expected: "ROOT or MOTION", found: t.into() }));
                };
                let joint = open.joint;
                tk.expect("Site")?;
                tk.expect("{")?;
                tk.expect("OFFSET")?;
                let v = tk.vec3()?;
                tk.expect("}")?;
                match joints.get_mut(joint) {
                    Some(j) if j.end_site.is_none() => j.end_site = Some(v),
                    _ => return Err(tk.err(BvhProblem::Structure("a second End Site in one joint"))),
                }
            }
            "}" => {
                let Some(open) = stack.pop() else {
                    return Err(tk.err(BvhProblem::Unexpected { expected: "ROOT or MOTION", found: t.into() }));
                };
                if !open.has_offset {
                    return Err(tk.err(BvhProblem::Structure("a joint without OFFSET")));
                }
            }
            "MOTION" if stack.is_empty() && !joints.is_empty() => break,
            _ => {
                let expected = if stack.is_empty() {
                    if joints.is_empty() {
                        "ROOT"
                    } else {
                        "ROOT or MOTION"
                    }
                } else {
                    "JOINT, OFFSET, CHANNELS, End Site or }"
                };
                return Err(tk.err(BvhProblem::Unexpected { expected, found: quote(t) }));
            }
        }
    }
    if let Some(extra) = tk.rest_of_line().first() {
        return Err(tk.err(BvhProblem::Unexpected { expected: "end of line after MOTION", found: quote(extra) }));
    }
    let motion_line = tk.line;
    let (frames, frame_time_s) = read_motion(&mut tk.lines, motion_line, channel_total, text.len())?;
    Ok(Bvh { joints, frame_time_s, frames })
}

/// The non-blank lines after `MOTION`, with 1-based numbers.
fn next_nonblank<'a>(lines: &mut std::iter::Enumerate<std::str::Lines<'a>>) -> Option<(usize, &'a str)> {
    lines.find(|(_, l)| !l.trim().is_empty()).map(|(i, l)| (i + 1, l.trim()))
}

/// The value after `label` (`"Frames:"`) on a header line, also accepting `Frames :`.
fn labelled<'a>(line: &'a str, words: &[&str]) -> Option<&'a str> {
    let mut rest = line;
    for w in words {
        rest = rest.trim_start().strip_prefix(w)?;
    }
    let rest = rest.trim_start().strip_prefix(':')?;
    Some(rest.trim())
}

fn read_motion(
    lines: &mut std::iter::Enumerate<std::str::Lines<'_>>,
    motion_line: usize,
    channels: usize,
    bytes: usize,
) -> Result<(Vec<Vec<f64>>, f64), BvhError> {
    let (line, l) = next_nonblank(lines)
        .ok_or(BvhError { line: motion_line, what: BvhProblem::UnexpectedEnd("Frames: after MOTION") })?;
    let value = labelled(l, &["Frames"])
        .ok_or_else(|| BvhError { line, what: BvhProblem::Unexpected { expected: "Frames:", found: quote(l) } })?;
    let declared: usize = value.parse().map_err(|_| BvhError { line, what: BvhProblem::BadNumber(quote(value)) })?;
    let fits =
        if channels == 0 { declared <= bytes } else { declared.checked_mul(channels).is_some_and(|n| n <= bytes) };
    if !fits {
        return Err(BvhError { line, what: BvhProblem::TooManyFrames { frames: declared, channels, bytes } });
    }
    let (line, l) =
        next_nonblank(lines).ok_or(BvhError { line, what: BvhProblem::UnexpectedEnd("Frame Time: after Frames:") })?;
    let value = labelled(l, &["Frame", "Time"])
        .ok_or_else(|| BvhError { line, what: BvhProblem::Unexpected { expected: "Frame Time:", found: quote(l) } })?;
    let frame_time_s = number(value, line)?;
    if frame_time_s < 0.0 {
        return Err(BvhError { line, what: BvhProblem::BadNumber(quote(value)) });
    }
    let mut last_line = line;
    let mut frames: Vec<Vec<f64>> = Vec::new();
    if channels == 0 {
        frames.resize(declared, Vec::new());
    }
    while let Some((line, l)) = next_nonblank(lines) {
        last_line = line;
        if frames.len() >= declared {
            return Err(BvhError { line, what: BvhProblem::FrameCount { declared, found: frames.len() + 1 } });
        }
        let mut row = Vec::with_capacity(channels);
        for tok in l.split_whitespace() {
            if row.len() == channels {
                let found = l.split_whitespace().count();
                return Err(BvhError {
                    line,
                    what: BvhProblem::FrameWidth { frame: frames.len(), found, expected: channels },
                });
            }
            row.push(number(tok, line)?);
        }
        if row.len() != channels {
            return Err(BvhError {
                line,
                what: BvhProblem::FrameWidth { frame: frames.len(), found: row.len(), expected: channels },
            });
        }
        frames.push(row);
    }
    if frames.len() != declared {
        return Err(BvhError { line: last_line, what: BvhProblem::FrameCount { declared, found: frames.len() } });
    }
    Ok((frames, frame_time_s))
}

fn invalid(msg: String) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidInput, msg)
}

fn write_num<W: Write>(out: &mut W, v: f64, decimals: usize) -> io::Result<()> {
    if !v.is_finite() {
        return Err(invalid(format!("non-finite value {v} cannot be written to BVH")));
    }
    // Avoid "-0.000000": it reads back the same but looks odd.
    let s = format!("{v:.decimals$}");
    if s.starts_with('-') && s[1..].bytes().all(|b| b == b'0' || b == b'.') {
        write!(out, "{}", &s[1..])
    } else {
        out.write_all(s.as_bytes())
    }
}

fn write_vec3<W: Write>(out: &mut W, v: &[f64; 3], decimals: usize) -> io::Result<()> {
    for x in v {
        out.write_all(b" ")?;
        write_num(out, *x, decimals)?;
    }
    out.write_all(b"\n")
}

/// Writes a BVH file: the same hierarchy, channel orders and End Sites, tab-indented (at most 32
/// levels deep; the braces carry the structure), LF line ends,
/// every number with `decimals` digits after the point (callers use 6; 10 reproduces values to
/// 5e-11), the frame time in the shortest form that reads back exactly.
///
/// Joints are written depth-first from each root, children in index order, and each frame row in
/// that order (taking each joint's values from `channel_offset`), so a [`Bvh`] from [`read_bvh`]
/// is written in its own order.
///
/// # Errors
///
/// `InvalidInput` for a [`Bvh`] that cannot be written: a parent index that is not smaller than the
/// joint's, a name that would not read back (empty, whitespace other than single inner spaces, or a
/// last word `{`), a frame row too short for a joint's
/// channels, a non-finite number or a negative frame time; and the errors of `out`.
pub fn write_bvh<W: Write>(out: W, bvh: &Bvh, decimals: usize) -> io::Result<()> {
    let mut out = io::BufWriter::new(out);
    let n = bvh.joints.len();
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); n];
    let mut roots = Vec::new();
    for (i, j) in bvh.joints.iter().enumerate() {
        let words: Vec<&str> = j.name.split_whitespace().collect();
        if words.is_empty() || words.join(" ") != j.name || words.last() == Some(&"{") {
            return Err(invalid(format!("joint {i}: name {:?} cannot be written to BVH", quote(&j.name))));
        }
        match j.parent {
            None => roots.push(i),
            Some(p) if p < i => children[p].push(i),
            Some(p) => return Err(invalid(format!("joint {i}: parent {p} does not come before it"))),
        }
    }
    if roots.is_empty() {
        return Err(invalid("a BVH file needs at least one joint".into()));
    }
    if !bvh.frame_time_s.is_finite() || bvh.frame_time_s < 0.0 {
        return Err(invalid(format!("frame time {} cannot be written", bvh.frame_time_s)));
    }
    // Depth-first order, with enter/leave events for the braces.
    let mut order = Vec::with_capacity(n);
    out.write_all(b"HIERARCHY\n")?;
    for &root in &roots {
        // (joint, next child to visit)
        let mut stack: Vec<(usize, usize)> = vec![(root, 0)];
        let mut entered = false;
        while let Some(&(j, next)) = stack.last() {
            let depth = stack.len() - 1;
            // Indentation is capped so a hostile 10 000-deep chain does not write quadratic output.
            let indent = "\t".repeat(depth.min(MAX_INDENT));
            let joint = &bvh.joints[j];
            if !entered {
                let kw = if depth == 0 { "ROOT" } else { "JOINT" };
                writeln!(out, "{indent}{kw} {}\n{indent}{{", joint.name)?;
                write!(out, "{indent}\tOFFSET")?;
                write_vec3(&mut out, &joint.offset, decimals)?;
                write!(out, "{indent}\tCHANNELS {}", joint.channels.len())?;
                for c in &joint.channels {
                    write!(out, " {}", c.name())?;
                }
                out.write_all(b"\n")?;
                order.push(j);
            }
            if let Some(&child) = children[j].get(next) {
                if let Some(top) = stack.last_mut() {
                    top.1 += 1;
                }
                stack.push((child, 0));
                entered = false;
                continue;
            }
            if let Some(e) = &joint.end_site {
                write!(out, "{indent}\tEnd Site\n{indent}\t{{\n{indent}\t\tOFFSET")?;
                write_vec3(&mut out, e, decimals)?;
                writeln!(out, "{indent}\t}}")?;
            }
            writeln!(out, "{indent}}}")?;
            stack.pop();
            entered = true;
        }
    }
    writeln!(out, "MOTION\nFrames: {}\nFrame Time: {}", bvh.frames.len(), bvh.frame_time_s)?;
    for (f, row) in bvh.frames.iter().enumerate() {
        let mut first = true;
        for &j in &order {
            let joint = &bvh.joints[j];
            let values = row
                .get(joint.channel_offset..joint.channel_offset.saturating_add(joint.channels.len()))
                .ok_or_else(|| invalid(format!("frame {f}: row too short for joint {:?}", joint.name)))?;
            for &v in values {
                if !first {
                    out.write_all(b" ")?;
                }
                first = false;
                write_num(&mut out, v, decimals)?;
            }
        }
        out.write_all(b"\n")?;
    }
    out.flush()
}

/// World rotation and translation of every joint at `frame` (see [`joint_world_positions`]).
fn world_transforms(bvh: &Bvh, frame: usize) -> Vec<(Rotation3<f64>, Vector3<f64>)> {
    world_transforms_of_row(bvh, bvh.frames.get(frame).map_or(&[], Vec::as_slice))
}

/// Forward kinematics of one frame row (channel values in [`Bvh::frames`] layout): each joint's world
/// rotation and translation, in joint order, with the semantics of [`joint_world_positions`] (missing
/// values read as 0). Never panics.
pub fn world_transforms_of_row(bvh: &Bvh, row: &[f64]) -> Vec<(Rotation3<f64>, Vector3<f64>)> {
    let mut world: Vec<(Rotation3<f64>, Vector3<f64>)> = Vec::with_capacity(bvh.joints.len());
    for (i, joint) in bvh.joints.iter().enumerate() {
        let mut t = Vector3::from(joint.offset);
        let mut r = Rotation3::identity();
        for (k, &c) in joint.channels.iter().enumerate() {
            let v = joint.channel_offset.checked_add(k).and_then(|idx| row.get(idx)).copied().unwrap_or(0.0);
            if c.is_position() {
                t[c.axis()] = v;
            } else {
                let axis = match c.axis() {
                    0 => Vector3::x_axis(),
                    1 => Vector3::y_axis(),
                    _ => Vector3::z_axis(),
                };
                r *= Rotation3::from_axis_angle(&axis, v.to_radians());
            }
        }
        let parent = joint.parent.filter(|&p| p < i).and_then(|p| world.get(p)).copied();
        world.push(match parent {
            Some((pr, pt)) => (pr * r, pr * t + pt),
            None => (r, t),
        });
    }
    world
}

/// World positions at `frame`: one per joint (in [`Bvh::joints`] order), then one per End Site (in
/// the order of the joints that have one).
///
/// BVH semantics: a joint's local transform is the translation OFFSET, with each component that has a
/// position channel replaced by the channel value (see the module doc), times the rotations applied in the channel
/// order as written: `Zrotation Xrotation Yrotation` gives `R = Rz * Rx * Ry` (intrinsic rotations,
/// degrees, right-handed about the parent-frame axes of the joint). `world = parent_world * local`;
/// a joint's position is its world translation and an End Site's is `world * end_site_offset`.
///
/// A frame index past the end, or a row too short, reads the missing channels as 0 (the rest pose);
/// a parent index that does not come before the joint makes it a root. Never panics.
pub fn joint_world_positions(bvh: &Bvh, frame: usize) -> Vec<[f64; 3]> {
    let world = world_transforms(bvh, frame);
    let mut out: Vec<[f64; 3]> = world.iter().map(|(_, t)| [t.x, t.y, t.z]).collect();
    for (joint, (r, t)) in bvh.joints.iter().zip(&world) {
        if let Some(e) = &joint.end_site {
            let p = r * Vector3::from(*e) + t;
            out.push([p.x, p.y, p.z]);
        }
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    const TINY: &str = "HIERARCHY\r\nROOT Hips\r\n{\r\n\tOFFSET 1 2 3 \r\n\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\r\n\r\n\tJOINT Arm\r\n\t{\r\n\t\tOFFSET 10 0 0\r\n\t\tCHANNELS 3 Xrotation Zrotation Yrotation \r\n\t\tEnd Site\r\n\t\t{\r\n\t\t\tOFFSET 0 5 0\r\n\t\t}\r\n\t}\r\n}\r\nMOTION\r\nFrames:\t2\r\nFrame Time: .5e-1\r\n0 0 0 0 0 0 0 0 0\r\n\r\n100 0 0 90 0 0 90 0 0\r\n";

    fn close(a: [f64; 3], b: [f64; 3]) -> bool {
        a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-9)
    }

    #[test]
    fn tiny_file_and_fk_by_hand() {
        let b = read_bvh(TINY).unwrap();
        assert_eq!(b.joints.len(), 2);
        assert_eq!(b.joints[1].parent, Some(0));
        assert_eq!(b.joints[1].channels, vec![Channel::Xrotation, Channel::Zrotation, Channel::Yrotation]);
        assert_eq!(b.joints[1].channel_offset, 6);
        assert_eq!(b.joints[1].end_site, Some([0.0, 5.0, 0.0]));
        assert!((b.frame_time_s - 0.05).abs() < 1e-15);
        assert_eq!(b.frames.len(), 2);
        // Frame 0: the position channels (all 0) replace the OFFSET (1,2,3): Hips at the origin; Arm
        // at +10 x; End Site +5 y.
        let p = joint_world_positions(&b, 0);
        assert_eq!(p.len(), 3);
        assert!(close(p[0], [0.0, 0.0, 0.0]), "{:?}", p[0]);
        assert!(close(p[1], [10.0, 0.0, 0.0]));
        assert!(close(p[2], [10.0, 5.0, 0.0]));
        // Frame 1: Hips at the channels' (100,0,0), rotated Rz(90): x -> y, y -> -x. Arm local offset
        // (10,0,0) -> world (0,10,0): Arm at (100,10,0). Arm rotation Rx(90) (then Rz(0), Ry(0)); end
        // site (0,5,0): Rx(90) maps y -> z: (0,0,5); then Rz(90) of Hips keeps z: End Site at (100,10,5).
        let p = joint_world_positions(&b, 1);
        assert!(close(p[0], [100.0, 0.0, 0.0]), "{:?}", p[0]);
        assert!(close(p[1], [100.0, 10.0, 0.0]), "{:?}", p[1]);
        assert!(close(p[2], [100.0, 10.0, 5.0]), "{:?}", p[2]);
    }

    #[test]
    fn rotation_order_is_as_written() {
        // Joint with Zrotation 90 then Xrotation 90 (R = Rz * Rx): child offset (0,1,0):
        // Rx(90) (0,1,0) = (0,0,1); Rz(90) (0,0,1) = (0,0,1). Reversed order (Rx * Rz):
        // Rz(90) (0,1,0) = (-1,0,0); Rx(90) (-1,0,0) = (-1,0,0).
        let text = |order: &str| {
            format!(
                "HIERARCHY\nROOT A\n{{\nOFFSET 0 0 0\nCHANNELS 2 {order}\nEnd Site\n{{\nOFFSET 0 1 0\n}}\n}}\nMOTION\nFrames: 1\nFrame Time: 1\n90 90\n"
            )
        };
        let b = read_bvh(&text("Zrotation Xrotation")).unwrap();
        assert!(close(joint_world_positions(&b, 0)[1], [0.0, 0.0, 1.0]));
        let b = read_bvh(&text("Xrotation Zrotation")).unwrap();
        assert!(close(joint_world_positions(&b, 0)[1], [-1.0, 0.0, 0.0]));
        // Out-of-range frames read as the rest pose, without panicking.
        assert!(close(joint_world_positions(&b, 7)[1], [0.0, 1.0, 0.0]));
    }

    #[test]
    fn tiny_round_trip() {
        let b = read_bvh(TINY).unwrap();
        let mut out = Vec::new();
        write_bvh(&mut out, &b, 6).unwrap();
        let back = read_bvh(std::str::from_utf8(&out).unwrap()).unwrap();
        assert_eq!(back, b);
    }

    fn reference_files() -> Vec<(String, String)> {
        let Some(dir) = crate::formats::require_reference_data() else { return Vec::new() };
        let mut files: Vec<_> = std::fs::read_dir(dir.join("bvh"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "bvh"))
            .collect();
        files.sort();
        files
            .into_iter()
            .map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read_to_string(&p).unwrap()))
            .collect()
    }

    #[test]
    fn reference_files_parse() {
        // (file, joints, End Sites, frames, frame time) from the files' headers.
        let expected: &[(&str, usize, usize, usize, f64)] = &[
            ("bandai1_walk_normal_001.bvh", 22, 5, 195, 0.0333333),
            ("bandai2_wave-left-hand_active_011.bvh", 22, 5, 19, 0.0333333),
            ("biovision_example.bvh", 18, 5, 2, 0.033333),
            ("cmu_131_01.bvh", 31, 7, 994, 0.0083333),
            ("lafan1resolved_Geno_bind.bvh", 75, 21, 2, 0.016667),
            ("mixamo_test_freebvh.bvh", 55, 15, 69, 0.0333333),
        ];
        let files = reference_files();
        if files.is_empty() {
            return;
        }
        assert_eq!(files.len(), expected.len());
        for ((name, text), &(ename, joints, ends, frames, ft)) in files.iter().zip(expected) {
            assert_eq!(name, ename);
            let b = read_bvh(text).unwrap_or_else(|e| panic!("{name}: {e}"));
            let end_sites = b.joints.iter().filter(|j| j.end_site.is_some()).count();
            println!(
                "{name}: {} joints, {end_sites} End Sites, {} channels, {} frames, frame time {} s, root {:?}",
                b.joints.len(),
                b.channel_count(),
                b.frames.len(),
                b.frame_time_s,
                b.joints[0].name
            );
            assert_eq!(b.joints.len(), joints, "{name}");
            assert_eq!(end_sites, ends, "{name}");
            assert_eq!(b.frames.len(), frames, "{name}");
            assert!((b.frame_time_s - ft).abs() < 1e-12, "{name}");
            assert!(b.frames.iter().all(|r| r.len() == b.channel_count()));
        }
    }

    fn assert_fk_close(a: &Bvh, b: &Bvh, frame: usize, what: &str) {
        let pa = joint_world_positions(a, frame);
        let pb = joint_world_positions(b, frame);
        assert_eq!(pa.len(), pb.len());
        let scale = pa.iter().flatten().fold(1.0f64, |m, v| m.max(v.abs()));
        for (i, (x, y)) in pa.iter().zip(&pb).enumerate() {
            for k in 0..3 {
                let d = (x[k] - y[k]).abs();
                assert!(
                    d <= 1e-6 * x[k].abs().max(scale * 1e-3).max(1.0),
                    "{what} frame {frame} point {i}: {x:?} vs {y:?}"
                );
            }
        }
    }

    #[test]
    fn reference_files_round_trip() {
        for (name, text) in reference_files() {
            let b = read_bvh(&text).unwrap();
            let mut out = Vec::new();
            write_bvh(&mut out, &b, 10).unwrap();
            let back = read_bvh(std::str::from_utf8(&out).unwrap()).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(back.joints.len(), b.joints.len());
            for (x, y) in b.joints.iter().zip(&back.joints) {
                assert_eq!(
                    (&x.name, x.parent, &x.channels, x.channel_offset),
                    (&y.name, y.parent, &y.channels, y.channel_offset)
                );
            }
            assert_eq!(back.frames.len(), b.frames.len());
            assert_eq!(back.frame_time_s.to_bits(), b.frame_time_s.to_bits());
            let step = if b.frames.len() > 100 { 10 } else { 1 };
            for f in (0..b.frames.len()).step_by(step) {
                assert_fk_close(&b, &back, f, &name);
            }
        }
    }

    fn err_line(text: &str) -> BvhError {
        match read_bvh(text) {
            Ok(_) => panic!("accepted malformed input:\n{text}"),
            Err(e) => {
                println!("{e}");
                e
            }
        }
    }

    #[test]
    fn malformed_inputs_give_line_numbers() {
        let ok = TINY.replace("\r\n", "\n");
        assert!(read_bvh(&ok).is_ok());
        // Truncated anywhere: an error, never a panic.
        for cut in 0..ok.len() {
            let t = &ok[..cut];
            if let Ok(b) = read_bvh(t) {
                // Cutting inside the last number still parses ("0" of "90"); anything else must not.
                assert_eq!(b.frames.len(), 2, "cut at {cut}");
            }
        }
        let e = err_line(&ok[..ok.find("MOTION").unwrap()]);
        assert!(matches!(e.what, BvhProblem::UnexpectedEnd(_)));
        // Bad number in an OFFSET (line 9).
        let e = err_line(&ok.replace("OFFSET 10 0 0", "OFFSET 10 x 0"));
        assert_eq!(e.line, 9);
        assert_eq!(e.what, BvhProblem::BadNumber("x".into()));
        let e = err_line(&ok.replace("OFFSET 10 0 0", "OFFSET 10 nan 0"));
        assert_eq!(e.line, 9);
        // Missing closing brace: the MOTION keyword arrives inside a joint (line 16).
        let e = err_line(&ok.replacen("\t}\n}\n", "\t}\n", 1));
        assert_eq!(e.line, 16);
        // Missing opening brace.
        let e = err_line(&ok.replacen("ROOT Hips\n{\n", "ROOT Hips\n", 1));
        assert_eq!(e.line, 3);
        // Unknown channel (line 10).
        let e = err_line(&ok.replace("Xrotation Zrotation", "Wrotation Zrotation"));
        assert_eq!(e.line, 10);
        assert!(matches!(e.what, BvhProblem::UnknownChannel(_)));
        // Wrong channel count on a frame line (line 22 is the second frame).
        let e = err_line(&ok.replace("100 0 0 90 0 0 90 0 0", "100 0 0 90 0 0 90 0"));
        assert_eq!(e.line, 22);
        assert_eq!(e.what, BvhProblem::FrameWidth { frame: 1, found: 8, expected: 9 });
        let e = err_line(&ok.replace("100 0 0 90 0 0 90 0 0", "100 0 0 90 0 0 90 0 0 1"));
        assert_eq!(e.line, 22);
        // Bad number in a frame.
        let e = err_line(&ok.replace("100 0 0 90", "100 0 0 9O"));
        assert_eq!(e.line, 22);
        // Frames: mismatch, both ways.
        let e = err_line(&ok.replace("Frames:\t2", "Frames:\t3"));
        assert_eq!(e.what, BvhProblem::FrameCount { declared: 3, found: 2 });
        let e = err_line(&ok.replace("Frames:\t2", "Frames:\t1"));
        assert_eq!(e.line, 22);
        // Hostile frame count.
        let e = err_line(&ok.replace("Frames:\t2", "Frames:\t99999999999999"));
        assert_eq!(e.line, 18);
        assert!(matches!(e.what, BvhProblem::TooManyFrames { .. }));
        let e = err_line(&ok.replace("Frame Time: .5e-1", "Frame Time: -1"));
        assert_eq!(e.line, 19);
        let e = err_line(&ok.replace("CHANNELS 3", "CHANNELS 7"));
        assert_eq!(e.line, 10);
        let e = err_line("");
        assert_eq!(e.line, 1);
        let e = err_line(&ok.replace("JOINT Arm", "JOINT Arm { {"));
        assert_eq!(e.line, 7);
        // Names are the rest of the line, inner whitespace collapsed; they round-trip.
        let spaced =
            read_bvh(&ok.replace("JOINT Arm", "JOINT  Left\tArm {").replacen("\t{\n\t\tOFFSET 10", "\t\tOFFSET 10", 1))
                .unwrap();
        assert_eq!(spaced.joints[1].name, "Left Arm");
        let mut out = Vec::new();
        write_bvh(&mut out, &spaced, 6).unwrap();
        assert_eq!(read_bvh(std::str::from_utf8(&out).unwrap()).unwrap(), spaced);
        // Too many joints.
        let mut deep = String::from("HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\n");
        for i in 0..MAX_JOINTS {
            deep.push_str(&format!("JOINT j{i}\n{{\nOFFSET 0 0 0\n"));
        }
        let e = err_line(&deep);
        assert_eq!(e.what, BvhProblem::TooManyJoints);
        assert_eq!(e.line, 4 + 3 * (MAX_JOINTS - 1) + 1);
    }

    #[test]
    fn deepest_allowed_chain_reads_and_writes() {
        let mut text = String::from("HIERARCHY\n");
        for i in 0..MAX_JOINTS {
            let kw = if i == 0 { "ROOT" } else { "JOINT" };
            text.push_str(&format!("{kw} j{i}\n{{\nOFFSET 0 1 0\nCHANNELS 1 Zrotation\n"));
        }
        text.push_str(&"}\n".repeat(MAX_JOINTS));
        text.push_str(&format!("MOTION\nFrames: 1\nFrame Time: 0.01\n{}\n", vec!["0"; MAX_JOINTS].join(" ")));
        let b = read_bvh(&text).unwrap();
        assert_eq!(b.joints.len(), MAX_JOINTS);
        let p = joint_world_positions(&b, 0);
        assert!((p[MAX_JOINTS - 1][1] - MAX_JOINTS as f64).abs() < 1e-9);
        let mut out = Vec::new();
        write_bvh(&mut out, &b, 6).unwrap();
        assert!(out.len() < 100 * text.len(), "no quadratic indentation");
        assert_eq!(read_bvh(std::str::from_utf8(&out).unwrap()).unwrap(), b);
    }

    use crate::formats::XorShift;

    /// The hierarchy (kept byte for byte) and the first 3 frames of a file, with `Frames:` adjusted.
    fn shortened(text: &str) -> String {
        let motion = text.find("MOTION").unwrap();
        let mut rest = text[motion..].split_inclusive('\n').filter(|l| !l.trim().is_empty());
        let mut out = text[..motion].to_string();
        out.push_str(rest.next().unwrap());
        let _frames = rest.next().unwrap();
        let time = rest.next().unwrap();
        let data: Vec<&str> = rest.take(3).collect();
        out.push_str(&format!("Frames: {}\n{time}", data.len()));
        data.iter().for_each(|l| out.push_str(l));
        out
    }

    #[test]
    fn fuzz_mutated_reference_files() {
        const TOKENS: &[&[u8]] = &[
            b"{",
            b"}",
            b"\n",
            b"\r\n",
            b" ",
            b"\t",
            b"End Site",
            b"JOINT x",
            b"ROOT",
            b"MOTION",
            b"CHANNELS 6",
            b"OFFSET",
            b"-",
            b"e999",
            b".",
            b"Frames: 5",
            b"1e308",
            b"\xff",
            b"nan",
            b"9999999999999999999999",
        ];
        let mut rng = XorShift(0x9E37_79B9_7F4A_7C15);
        let mut seeds: Vec<String> = reference_files().iter().map(|(_, t)| shortened(t)).collect();
        seeds.push(TINY.to_string());
        let (mut parsed, mut total) = (0, 0);
        for seed in &seeds {
            if let Err(e) = read_bvh(seed) {
                panic!("seed does not parse: {e}\n{seed}");
            }
            for _ in 0..2000 {
                let mut bytes = seed.as_bytes().to_vec();
                for _ in 0..1 + rng.below(3) {
                    let at = rng.below(bytes.len() + 1);
                    match rng.below(7) {
                        0 => {
                            if at < bytes.len() {
                                bytes[at] = rng.next() as u8;
                            }
                        }
                        5 | 6 => {
                            // Keeps the structure: a digit becomes another digit, a sign or a space.
                            if at < bytes.len() && bytes[at].is_ascii_digit() {
                                bytes[at] = b"0123456789- \t"[rng.below(13)];
                            }
                        }
                        1 => {
                            let len = rng.below(64).min(bytes.len() - at);
                            bytes.drain(at..at + len);
                        }
                        2 => {
                            let t = TOKENS[rng.below(TOKENS.len())];
                            bytes.splice(at..at, t.iter().copied());
                        }
                        3 => bytes.truncate(at),
                        _ => {
                            let from = rng.below(bytes.len());
                            let len = rng.below(200).min(bytes.len() - from);
                            let chunk: Vec<u8> = bytes[from..from + len].to_vec();
                            bytes.splice(at..at, chunk);
                        }
                    }
                }
                let text = String::from_utf8_lossy(&bytes);
                total += 1;
                if let Ok(b) = read_bvh(&text) {
                    parsed += 1;
                    let _ = joint_world_positions(&b, 0);
                    let mut out = Vec::new();
                    write_bvh(&mut out, &b, 6).unwrap();
                    let back = read_bvh(std::str::from_utf8(&out).unwrap()).unwrap();
                    assert_eq!(back.joints.len(), b.joints.len());
                    assert_eq!(back.frames.len(), b.frames.len());
                }
            }
        }
        println!("fuzz: {parsed} of {total} mutated inputs parsed");
        assert!(total > 0);
    }
}
