//! C3D files: a writer (Intel, float points) and a bounds-checked reader.
//!
//! # Layout (what the writer produces and the reader expects)
//!
//! A C3D file is a sequence of 512-byte blocks; a "word" is 2 bytes. The writer writes the Intel
//! processor type (84): little-endian words, IEEE reals. The reader also takes DEC (85: little-endian
//! words, VAX F-floating reals) and SGI/MIPS (86: big-endian words, IEEE reals); the processor byte
//! (parameter section byte 4) sets the byte order of everything, header included.
//!
//! * **Block 1, header.** Byte 0: first parameter block (2). Byte 1: key `0x50`. Then, by 1-based word:
//!   2 point count; 3 analog measurements per frame (channels x samples per frame); 4 and 5 first and
//!   last frame (1-based, u16, saturating at `0xFFFF`); 6 maximum interpolation gap; 7-8 `f32` scale
//!   (negative = float data); 9 first data block (1-based); 10 analog samples per frame; 11-12 `f32`
//!   frame rate; 148 label/range key (0: none); 150 `0x3039` (4-character event labels); 151 event
//!   count (0). The rest is zero.
//! * **Parameter section** from that block: 4 bytes (1, `0x50`, number of parameter blocks,
//!   processor type 84; the reader only uses the last, as Qualisys writes 0, 0 for the first two),
//!   then records. A record is `i8 name_len` (negative = locked, 0 = end),
//!   `i8 id` (negative: a group with id `-id`; positive: a parameter of group `id`), the name,
//!   `u16 offset` to the next record counted from the offset field itself (0 = last record), then for
//!   a group `u8 desc_len` + description, and for a parameter `i8 type` (-1 char, 1 byte, 2 int16,
//!   4 float), `u8 ndims`, `ndims` u8 dimensions, the data (first dimension fastest), `u8 desc_len`
//!   + description. Character arrays are fixed width (`dims[0]` bytes each), padded with spaces.
//! * **Frame count.** `POINT:FRAMES` (an int16 read as unsigned, or a float), unless it is 65535:
//!   then `TRIAL:ACTUAL_START_FIELD`/`ACTUAL_END_FIELD` (32-bit frame numbers as two int16 words,
//!   low word first) or `POINT:LONG_FRAMES`. The header words 4-5 are the fallback (c3d.org, "The C3D
//!   frame count"). The writer writes `POINT:FRAMES` (65535 from 65535 frames on), `TRIAL` and the
//!   header (saturating). It pads the data to whole blocks, except after a saturated count: ezc3d
//!   1.7.2 then reads frames up to the end of the file and would take padding for frames.
//! * **Data** from the data block: per frame, per point X, Y, Z and a 4th word, then the analog
//!   samples (`samples_per_frame` rows of `channels` values). Float files store `f32`s; integer
//!   files `i16`s multiplied by `POINT:SCALE`.
//!
//! # The 4th point word: residual and camera mask
//!
//! It is a 16-bit quantity: **low byte = residual / |POINT:SCALE|, high byte = camera mask**
//! (bit i = camera i+1 contributed; 7 bits; bit 15 set, i.e. a negative word, = invalid point). In
//! integer files it is the `i16` word itself; in float files it is an `f32` whose integer value is
//! that word, and an invalid point is written as `-1.0` with zero coordinates. The reader also takes
//! NaN coordinates as invalid (Vicon marks missing points that way, with a 4th word of 0).
//!
//! This is the C3D user guide's convention, py-c3d's (`residual = word & 0xff`,
//! `cameras = (word & 0x7f00) >> 8`) and the one the c3d.org sample files use:
//! `sample01_Eb015pr.c3d` frame 1 point RFT1 has the 4th word `15888.0 = 0x3E10`, i.e. residual
//! 16 x 0.083333 = 1.3333 and camera mask 62 (cameras 2-6).
//!
//! ezc3d 1.7.2 reads the two bytes the other way round (camera mask from the low byte, residual from
//! the high byte, in both integer and float files: issue pyomeca/ezc3d#386, open), so through ezc3d a
//! mocapd file shows `residual = camera_mask x |scale|`. The positions and the valid/invalid flag
//! are unaffected. We follow the standard.
//!
//! # Residual quantisation
//!
//! The residual gets one byte, in units of |POINT:SCALE|. In float files that scale only sets the
//! residual resolution, so the writer picks it: the smallest 1-2-5 step (1e-6, 2e-6, 5e-6, 1e-5, ...)
//! with `255 x step >= largest residual in the file`. Residuals are rounded to that step (and clamped
//! to 255 steps). A residual that is a whole multiple `k as f32 * step` reads back bit for bit.
//!
//! # What the reader handles
//!
//! Integer and float files, with `POINT:SCALE`, residual and mask unpacking, analog channels
//! converted as `(raw - ANALOG:OFFSET) x ANALOG:SCALE x ANALOG:GEN_SCALE` (offsets signed unless
//! `ANALOG:FORMAT = UNSIGNED`, with -32768 read as 32768), `LABELS2`-style
//! continuation parameters, and frame counts past 65535 (see "Frame count" above).
//! Intel, DEC and SGI/MIPS processor types (the c3d.org sample01 trial reads identically from all
//! three). A file whose data holds fewer frames than it declares keeps the whole frames it holds
//! (trailing all-zero frames taken as padding) and says so in [`C3dFile::notes`]. Every read is
//! bounds-checked: malformed input gives a [`C3dError`], never a panic.
//!
//! Sources: ezc3d `src/Header.cpp`, `Parameters.cpp`, `Parameter.cpp`, `Point.cpp`; py-c3d
//! `c3d/reader.py`; the c3d.org sample files in the shared reference data.

use std::io::Write;

/// Byte 1 of the header (and byte 1 of the parameter section).
const KEY: u8 = 0x50;
/// Size of a C3D block.
const BLOCK: usize = 512;
/// Header word 150 value meaning "4-character event labels".
const FOUR_CHAR_LABELS: u16 = 0x3039;
/// Largest value of a u16 header frame number; the header saturates there.
const HEADER_FRAME_MAX: u32 = 0xFFFF;
/// `POINT:FRAMES` value that means "more frames: see `TRIAL`" (c3d.org frame-count rules).
const SATURATED_FRAMES: usize = 0xFFFF;
/// Items per parameter of a series (`LABELS`, `LABELS2`, ...): a dimension is one byte.
const SERIES_CHUNK: usize = 255;
/// Largest frame count accepted for a file with neither points nor analog channels (such frames
/// take no bytes, so the file size does not bound them).
const MAX_EMPTY_FRAMES: usize = 1 << 20;

/// Processor type of a C3D file (parameter section byte 3): byte order and float format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Processor {
    /// Intel (84): little-endian, IEEE floats. The only type the writer produces.
    #[default]
    Intel,
    /// DEC/VAX (85): little-endian integers, VAX F-floats.
    Dec,
    /// SGI/MIPS (86): big-endian, IEEE floats.
    Mips,
}

impl Processor {
    /// The byte that names this processor type in the parameter section (84, 85, 86).
    pub fn code(self) -> u8 {
        match self {
            Processor::Intel => 84,
            Processor::Dec => 85,
            Processor::Mips => 86,
        }
    }

    /// The processor type named by a parameter-section byte, if it is one of 84, 85, 86.
    pub fn from_code(code: u8) -> Option<Self> {
        match code {
            84 => Some(Processor::Intel),
            85 => Some(Processor::Dec),
            86 => Some(Processor::Mips),
            _ => None,
        }
    }
}

/// One valid point sample. An invalid (unseen) point is `None` in [`C3dFile::frames`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointSample {
    /// Coordinates in the file's `POINT:UNITS` (mocapd writes `"mm"`).
    pub xyz: [f32; 3],
    /// Residual in `POINT:UNITS`, >= 0 (0 conventionally means interpolated or modelled). Stored in
    /// one byte: see the module docs for the quantisation.
    pub residual: f32,
    /// Camera contribution mask: bit i set = camera i+1 contributed. 7 bits (bit 7 must be clear).
    pub camera_mask: u8,
}

/// The content of a C3D file that mocapd writes and reads: 3D points, analog channels, rates.
#[derive(Debug, Clone, PartialEq)]
pub struct C3dFile {
    /// One label per point (`POINT:LABELS`, `LABELS2`, ...). Trailing spaces are not kept.
    pub point_labels: Vec<String>,
    /// One description per point, or empty on write (written as empty strings). The reader always
    /// gives one per point.
    pub point_descriptions: Vec<String>,
    /// Point frame rate, Hz (`POINT:RATE`).
    pub point_rate_hz: f32,
    /// Units of the coordinates and residuals (`POINT:UNITS`), e.g. `"mm"`.
    pub point_units: String,
    /// Number of the first frame, 1-based as in the header (files counting from 0 read as 1).
    pub first_frame: u32,
    /// `frames[f][p]`: point `p` in frame `f`; `None` = invalid (a negative 4th word on disk).
    pub frames: Vec<Vec<Option<PointSample>>>,
    /// One label per analog channel (`ANALOG:LABELS`, ...). Empty = no analog data.
    pub analog_labels: Vec<String>,
    /// Analog sample rate, Hz (`ANALOG:RATE`): a whole multiple of the point rate when there are
    /// channels.
    pub analog_rate_hz: f32,
    /// Per frame, `samples_per_frame x channels` values (sample-major: all channels of the first
    /// sample, then the second, ...), in physical units after `ANALOG:SCALE`/`OFFSET`/`GEN_SCALE`.
    /// Empty when there are no channels. The writer stores them as floats with scale 1 and offset 0,
    /// and labels every channel's `ANALOG:UNITS` as `"V"`.
    pub analog: Vec<Vec<f32>>,
    /// Processor type the file was read with. The writer always writes Intel and ignores this.
    pub processor: Processor,
    /// `MANUFACTURER:SOFTWARE`, e.g. `"mocapd 0.1.0"`.
    pub software: String,
    /// Events of the `EVENT` parameter group (`USED`, `LABELS`, `CONTEXTS`, `TIMES` as minutes and
    /// seconds), in file order. Read tolerantly: a malformed `EVENT` group gives no events rather than
    /// losing the file. The writer writes `EVENT:USED`, `LABELS`, `CONTEXTS` and `TIMES` from these.
    /// When a file's events could not be read whole (a malformed or inconsistent group), those
    /// parameters stay in [`C3dFile::groups`] instead and are written back from there unchanged.
    pub events: Vec<C3dEvent>,
    /// The header's events (words 150-234: at most 18, each a time, a label of up to 4 characters and
    /// a display flag), the older place for events that Vicon Workstation and many gait tools still
    /// fill. Read and written back.
    pub header_events: Vec<C3dHeaderEvent>,
    /// What the reader tolerated in a malformed file, one sentence each (empty for a sound file; the
    /// writer ignores it), e.g. a frame count the data cannot hold.
    pub notes: Vec<String>,
    /// Every parameter group of the file with the parameters not mapped to the fields above (force
    /// plates, subjects, events, vendor groups, `POINT:X_SCREEN`, ...), in file order. The writer
    /// writes them all back after its own, so a read-write round trip keeps every parameter group;
    /// the four groups it writes itself (POINT, ANALOG, TRIAL, MANUFACTURER) appear here only when
    /// they hold parameters beyond its own.
    pub groups: Vec<C3dGroup>,
}

/// One parameter group of a C3D file, with the parameters the reader does not map to [`C3dFile`]'s
/// own fields (see [`C3dFile::groups`]).
#[derive(Debug, Clone, PartialEq)]
pub struct C3dGroup {
    /// The group's name (`FORCE_PLATFORM`, `SUBJECTS`, `EVENT`, ...).
    pub name: String,
    /// Its description.
    pub description: String,
    /// Its parameters, in file order.
    pub parameters: Vec<C3dParameter>,
}

/// One parameter of a C3D group, as stored (numbers in their C3D type, any processor decoded).
#[derive(Debug, Clone, PartialEq)]
pub struct C3dParameter {
    /// The parameter's name.
    pub name: String,
    /// Its description.
    pub description: String,
    /// Dimensions, first fastest (empty for a scalar).
    pub dims: Vec<usize>,
    /// The values.
    pub value: C3dValue,
}

/// The data of a [`C3dParameter`].
#[derive(Debug, Clone, PartialEq)]
pub enum C3dValue {
    /// Characters (type -1), fixed-width strings padded with spaces, as bytes.
    Char(Vec<u8>),
    /// Bytes (type 1).
    Byte(Vec<u8>),
    /// 16-bit integers (type 2).
    Int(Vec<i16>),
    /// 32-bit reals (type 4).
    Float(Vec<f32>),
}

/// Whether the writer writes `GROUP:NAME` itself from [`C3dFile`]'s fields (so the reader does not
/// keep it in [`C3dFile::groups`] and the writer does not copy it from there). Continuations
/// (`LABELS2`, ...) count as their first parameter. `ANALOG:FORMAT` and `BITS` describe integer
/// samples, which the writer never writes.
fn managed(group: &str, name: &str) -> bool {
    let base = name.trim_end_matches(|c: char| c.is_ascii_digit());
    let base = if base.len() < name.len() && !base.is_empty() { base } else { name };
    let is = |names: &[&str]| names.iter().any(|n| n.eq_ignore_ascii_case(name) || n.eq_ignore_ascii_case(base));
    match group.to_ascii_uppercase().as_str() {
        "POINT" => {
            is(&["USED", "SCALE", "RATE", "DATA_START", "FRAMES", "LABELS", "DESCRIPTIONS", "UNITS", "LONG_FRAMES"])
        }
        "ANALOG" => is(&["USED", "RATE", "GEN_SCALE", "LABELS", "SCALE", "OFFSET", "UNITS", "FORMAT", "BITS"]),
        "TRIAL" => is(&["ACTUAL_START_FIELD", "ACTUAL_END_FIELD"]),
        "MANUFACTURER" => is(&["COMPANY", "SOFTWARE", "VERSION_LABEL"]),
        _ => false,
    }
}

/// The groups the writer always writes, with their ids.
const WRITER_GROUPS: [(&str, u8); 4] = [("POINT", 1), ("ANALOG", 2), ("TRIAL", 3), ("MANUFACTURER", 4)];

/// One event of the C3D header.
#[derive(Debug, Clone, PartialEq)]
pub struct C3dHeaderEvent {
    /// Label, at most 4 ASCII characters (`RHS`); trailing spaces and NULs are not kept.
    pub label: String,
    /// Time from the start of the capture, s.
    pub time_s: f32,
    /// The display flag (byte 0 on disk = displayed).
    pub displayed: bool,
}

/// Most events the header holds.
pub const HEADER_EVENTS_MAX: usize = 18;

/// One event of a C3D file (`EVENT` parameter group).
#[derive(Debug, Clone, PartialEq)]
pub struct C3dEvent {
    /// `EVENT:LABELS`, e.g. `"Foot Strike"`.
    pub label: String,
    /// `EVENT:CONTEXTS`, e.g. `"Left"` (empty when absent).
    pub context: String,
    /// `EVENT:TIMES`: minutes * 60 + seconds, from the start of the capture.
    pub time_s: f64,
}

impl C3dFile {
    /// Replace the events: sets [`C3dFile::events`] and removes the rest of the `EVENT` group from
    /// [`C3dFile::groups`] (per-event arrays such as `ICON_IDS` or `DESCRIPTIONS` would no longer match
    /// the new events), so the writer writes the `EVENT` group from `events` alone.
    pub fn set_events(&mut self, events: Vec<C3dEvent>) {
        self.events = events;
        self.groups.retain(|g| !g.name.eq_ignore_ascii_case("EVENT"));
    }

    /// Metres per unit of [`C3dFile::point_units`]: `mm` (and an empty string, the common default),
    /// `cm`, `m`, any case; `None` for anything else.
    pub fn metres_per_unit(&self) -> Option<f64> {
        match self.point_units.trim().to_ascii_lowercase().as_str() {
            "mm" | "" => Some(1e-3),
            "cm" => Some(1e-2),
            "m" => Some(1.0),
            _ => None,
        }
    }

    /// Whether [`C3dFile::groups`] carries the `EVENT` group's own events (`EVENT:USED`).
    fn groups_carry_events(&self) -> bool {
        self.groups
            .iter()
            .filter(|g| g.name.eq_ignore_ascii_case("EVENT"))
            .any(|g| g.parameters.iter().any(|p| p.name.eq_ignore_ascii_case("USED")))
    }
}

impl Default for C3dFile {
    /// An empty file: no points, no frames, millimetres, first frame 1, Intel.
    fn default() -> Self {
        C3dFile {
            point_labels: Vec::new(),
            point_descriptions: Vec::new(),
            point_rate_hz: 0.0,
            point_units: "mm".to_string(),
            first_frame: 1,
            frames: Vec::new(),
            analog_labels: Vec::new(),
            analog_rate_hz: 0.0,
            analog: Vec::new(),
            processor: Processor::Intel,
            software: String::new(),
            events: Vec::new(),
            header_events: Vec::new(),
            notes: Vec::new(),
            groups: Vec::new(),
        }
    }
}

/// Why a C3D file could not be read or written.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum C3dError {
    /// The file ends inside a structure that it says is there.
    #[error("C3D file is truncated: {what} at byte offset {offset} runs past the end of the file")]
    Truncated {
        /// What was being read.
        what: &'static str,
        /// Byte offset where that structure starts.
        offset: usize,
    },
    /// The second byte of the file is not the C3D key 0x50: not a C3D file (files with leading
    /// zero bytes, which ezc3d skips, are rejected too).
    #[error("not a C3D file: the second byte is {found:#04x}, a C3D file has the key 0x50 there")]
    BadKey {
        /// The byte found.
        found: u8,
    },
    /// The header holds an impossible value.
    #[error("bad C3D header: {0}")]
    BadHeader(String),
    /// The processor-type byte of the parameter section is not 84 (Intel), 85 (DEC) or 86 (MIPS).
    #[error("bad C3D processor type {0} (parameter section byte 4): expected 84 Intel, 85 DEC or 86 MIPS")]
    BadProcessor(u8),
    /// A parameter has the wrong type or an impossible value.
    #[error("bad C3D parameter {group}:{name}: {why}")]
    BadParameter {
        /// Group name.
        group: String,
        /// Parameter name.
        name: String,
        /// What is wrong with it.
        why: String,
    },
    /// A valid C3D feature this reader does not handle (yet).
    #[error("unsupported C3D file: {0}")]
    Unsupported(String),
    /// The content given to the writer cannot be stored as C3D.
    #[error("cannot write C3D: {0}")]
    InvalidInput(String),
    /// The output failed.
    #[error("I/O error while writing C3D: {0}")]
    Io(#[from] std::io::Error),
}

// ------------------------------------------------------------------------------------------------
// Writer
// ------------------------------------------------------------------------------------------------

/// Residual steps the writer can choose from (1-2-5 series), as exact nearest `f32`s.
const RESIDUAL_STEPS: [f32; 39] = [
    1e-6, 2e-6, 5e-6, 1e-5, 2e-5, 5e-5, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2, 1e-1, 2e-1, 5e-1, 1.0,
    2.0, 5.0, 1e1, 2e1, 5e1, 1e2, 2e2, 5e2, 1e3, 2e3, 5e3, 1e4, 2e4, 5e4, 1e5, 2e5, 5e5, 1e6, 2e6, 5e6,
];

/// The residual step (|POINT:SCALE|) the writer uses for a file whose largest residual is `max`.
pub fn residual_step_for(max_residual: f32) -> f32 {
    let mut last = RESIDUAL_STEPS[RESIDUAL_STEPS.len() - 1];
    for step in RESIDUAL_STEPS {
        last = step;
        // The relative slack absorbs the f32 rounding of the steps (0.01f32 x 255 < 2.55f32).
        if f64::from(step) * 255.0 * (1.0 + 1e-6) >= f64::from(max_residual) {
            break;
        }
    }
    last
}

/// Numbers the writer derives from a checked [`C3dFile`].
struct Plan {
    n_points: usize,
    channels: usize,
    samples_per_frame: usize,
    residual_step: f32,
    first_frame: u32,
    /// Last frame number (first + frames - 1), or first - 1 for an empty file.
    last_frame: u32,
}

fn invalid(msg: impl Into<String>) -> C3dError {
    C3dError::InvalidInput(msg.into())
}

fn check(file: &C3dFile) -> Result<Plan, C3dError> {
    let n_points = file.point_labels.len();
    if n_points > usize::from(u16::MAX) {
        return Err(invalid(format!("{n_points} points; C3D holds at most 65535")));
    }
    if !file.point_descriptions.is_empty() && file.point_descriptions.len() != n_points {
        return Err(invalid(format!(
            "{} point descriptions for {n_points} points (give one per point, or none)",
            file.point_descriptions.len()
        )));
    }
    if !(file.point_rate_hz.is_finite() && file.point_rate_hz > 0.0) {
        return Err(invalid(format!("point rate {} Hz: must be a positive number", file.point_rate_hz)));
    }
    if file.first_frame == 0 {
        return Err(invalid("first_frame is 1-based: 0 is not a frame number"));
    }
    if file.header_events.len() > HEADER_EVENTS_MAX {
        return Err(invalid(format!(
            "{} header events; the header holds at most {HEADER_EVENTS_MAX} (put the rest in events)",
            file.header_events.len()
        )));
    }
    for e in &file.header_events {
        if e.label.len() > 4 || !e.label.bytes().all(|b| b.is_ascii_graphic() || b == b' ') {
            return Err(invalid(format!("header event label {:?}: at most 4 ASCII characters", e.label)));
        }
        if !e.time_s.is_finite() {
            return Err(invalid(format!("header event {:?} at time {}", e.label, e.time_s)));
        }
    }
    for e in &file.events {
        check_str("event label", &e.label)?;
        check_str("event context", &e.context)?;
        if !(e.time_s.is_finite() && e.time_s >= 0.0) {
            return Err(invalid(format!("event {:?} at time {} s: must be finite and >= 0", e.label, e.time_s)));
        }
    }
    let n_frames = u32::try_from(file.frames.len()).map_err(|_| invalid("more than 2^32 frames"))?;
    let last_frame = (file.first_frame - 1)
        .checked_add(n_frames)
        .ok_or_else(|| invalid(format!("first frame {} + {n_frames} frames passes 2^32", file.first_frame)))?;

    let channels = file.analog_labels.len();
    let samples_per_frame = if channels == 0 {
        if file.analog.iter().any(|a| !a.is_empty()) {
            return Err(invalid("analog samples given but no analog channel labels"));
        }
        0
    } else {
        let ratio = f64::from(file.analog_rate_hz) / f64::from(file.point_rate_hz);
        let spf = ratio.round();
        if !(ratio.is_finite() && spf >= 1.0 && (ratio - spf).abs() <= 1e-6 * spf) {
            return Err(invalid(format!(
                "analog rate {} Hz is not a whole multiple of the point rate {} Hz",
                file.analog_rate_hz, file.point_rate_hz
            )));
        }
        let spf = spf as usize;
        if spf.checked_mul(channels).is_none_or(|m| m > usize::from(u16::MAX)) {
            return Err(invalid(format!("{channels} channels x {spf} samples per frame exceeds 65535")));
        }
        if file.analog.len() != file.frames.len() {
            return Err(invalid(format!(
                "{} frames of analog data for {} point frames",
                file.analog.len(),
                file.frames.len()
            )));
        }
        if let Some((f, a)) = file.analog.iter().enumerate().find(|(_, a)| a.len() != spf * channels) {
            return Err(invalid(format!(
                "frame {f} has {} analog values; {channels} channels x {spf} samples per frame = {}",
                a.len(),
                spf * channels
            )));
        }
        spf
    };

    let mut max_residual = 0.0f32;
    for (f, frame) in file.frames.iter().enumerate() {
        if frame.len() != n_points {
            return Err(invalid(format!("frame {f} has {} points, the file has {n_points} labels", frame.len())));
        }
        for (p, sample) in frame.iter().enumerate() {
            let Some(s) = sample else { continue };
            let label = &file.point_labels[p];
            if !s.xyz.iter().all(|c| c.is_finite()) {
                return Err(invalid(format!(
                    "frame {f} point {label}: coordinates {:?} are not finite (use None for an unseen point)",
                    s.xyz
                )));
            }
            if !(s.residual.is_finite() && s.residual >= 0.0) {
                return Err(invalid(format!("frame {f} point {label}: residual {} must be >= 0", s.residual)));
            }
            if s.camera_mask & 0x80 != 0 {
                return Err(invalid(format!(
                    "frame {f} point {label}: camera mask {:#04x} uses bit 7; C3D stores 7 camera bits",
                    s.camera_mask
                )));
            }
            max_residual = max_residual.max(s.residual);
        }
    }
    Ok(Plan {
        n_points,
        channels,
        samples_per_frame,
        residual_step: residual_step_for(max_residual),
        first_frame: file.first_frame,
        last_frame,
    })
}

/// Builds the parameter section.
struct ParamSection {
    buf: Vec<u8>,
}

/// Parameter types on disk.
const TYPE_CHAR: i8 = -1;
const TYPE_INT: i8 = 2;
const TYPE_FLOAT: i8 = 4;

/// Group ids the writer uses.
const G_POINT: u8 = 1;
const G_ANALOG: u8 = 2;
const G_TRIAL: u8 = 3;
const G_MANUFACTURER: u8 = 4;
/// Id of the `EVENT` group when the writer writes it from [`C3dFile::events`].
const G_EVENT: u8 = 5;

impl ParamSection {
    fn new() -> Self {
        // First record right after these 4 bytes; byte 2 (block count) is patched in finish().
        ParamSection { buf: vec![1, KEY, 0, Processor::Intel.code()] }
    }

    /// A group record with a description (at most 255 bytes, checked by the caller).
    fn group_described(&mut self, id: u8, name: &str, description: &str) {
        let description = description_bytes(description);
        self.buf.push(name.len() as u8);
        self.buf.push(0u8.wrapping_sub(id)); // -id as i8
        self.buf.extend_from_slice(name.as_bytes());
        // Offset field (2) + description length (1) + description.
        self.buf.extend_from_slice(&(3 + description.len() as u16).to_le_bytes());
        self.buf.push(description.len() as u8);
        self.buf.extend_from_slice(description.as_bytes());
    }

    /// Appends a parameter; returns the byte position of its data in the section.
    fn record(&mut self, group: u8, name: &str, kind: i8, dims: &[usize], data: &[u8]) -> Result<usize, C3dError> {
        self.record_described(group, name, kind, dims, data, "")
    }

    /// [`Self::record`] with a description (at most 255 bytes, checked by the caller).
    fn record_described(
        &mut self,
        group: u8,
        name: &str,
        kind: i8,
        dims: &[usize],
        data: &[u8],
        description: &str,
    ) -> Result<usize, C3dError> {
        let description = description_bytes(description);
        let dims8: Vec<u8> = dims
            .iter()
            .map(|&d| u8::try_from(d))
            .collect::<Result<_, _>>()
            .map_err(|_| invalid(format!("parameter {name}: dimensions {dims:?} exceed 255")))?;
        let offset = 2 + 1 + 1 + dims8.len() + data.len() + 1 + description.len();
        let offset = u16::try_from(offset).map_err(|_| invalid(format!("parameter {name}: {offset} bytes")))?;
        self.buf.push(name.len() as u8);
        self.buf.push(group);
        self.buf.extend_from_slice(name.as_bytes());
        self.buf.extend_from_slice(&offset.to_le_bytes());
        self.buf.push(kind as u8);
        self.buf.push(dims8.len() as u8);
        self.buf.extend_from_slice(&dims8);
        let at = self.buf.len();
        self.buf.extend_from_slice(data);
        self.buf.push(description.len() as u8);
        self.buf.extend_from_slice(description.as_bytes());
        Ok(at)
    }

    fn int(&mut self, group: u8, name: &str, value: u16) -> Result<usize, C3dError> {
        self.record(group, name, TYPE_INT, &[], &value.to_le_bytes())
    }

    fn float(&mut self, group: u8, name: &str, value: f32) -> Result<usize, C3dError> {
        self.record(group, name, TYPE_FLOAT, &[], &value.to_le_bytes())
    }

    fn ints(&mut self, group: u8, name: &str, values: &[u16]) -> Result<usize, C3dError> {
        let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.record(group, name, TYPE_INT, &[values.len()], &data)
    }

    fn floats(&mut self, group: u8, name: &str, values: &[f32]) -> Result<usize, C3dError> {
        let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.record(group, name, TYPE_FLOAT, &[values.len()], &data)
    }

    fn string(&mut self, group: u8, name: &str, value: &str) -> Result<usize, C3dError> {
        self.record(group, name, TYPE_CHAR, &[value.len()], value.as_bytes())
    }

    /// A fixed-width character array `[width, count]`, padded with spaces.
    fn strings<S: AsRef<str>>(&mut self, group: u8, name: &str, values: &[S]) -> Result<usize, C3dError> {
        let width = values.iter().map(|s| s.as_ref().len()).max().unwrap_or(0).max(1);
        let mut data = Vec::with_capacity(width * values.len());
        for s in values {
            let s = s.as_ref().as_bytes();
            data.extend_from_slice(s);
            data.resize(data.len() + (width - s.len()), b' ');
        }
        self.record(group, name, TYPE_CHAR, &[width, values.len()], &data)
    }

    /// `NAME`, `NAME2`, `NAME3`, ...: at most 255 items each; one empty `NAME` for no items.
    fn series<T>(
        &mut self,
        name: &str,
        items: &[T],
        mut write: impl FnMut(&mut Self, &str, &[T]) -> Result<usize, C3dError>,
    ) -> Result<(), C3dError> {
        if items.is_empty() {
            write(self, name, items)?;
        }
        for (i, chunk) in items.chunks(SERIES_CHUNK).enumerate() {
            let full = if i == 0 { name.to_string() } else { format!("{name}{}", i + 1) };
            write(self, &full, chunk)?;
        }
        Ok(())
    }

    /// Terminates the section and pads it to whole blocks; returns it and its block count.
    fn finish(mut self) -> Result<(Vec<u8>, u8), C3dError> {
        self.buf.extend_from_slice(&[0, 0]); // a record with a 0-length name ends the section
        let blocks = self.buf.len().div_ceil(BLOCK);
        let blocks8 = u8::try_from(blocks)
            .map_err(|_| invalid(format!("parameter section needs {blocks} blocks; C3D allows 255")))?;
        self.buf.resize(blocks * BLOCK, 0);
        self.buf[2] = blocks8;
        Ok((self.buf, blocks8))
    }
}

/// A description as written: free text of at most 255 bytes, cut at a character boundary (a longer
/// one, which only a damaged file gives, loses its tail rather than the file its rewrite).
fn description_bytes(description: &str) -> &str {
    let mut end = description.len().min(255);
    while !description.is_char_boundary(end) {
        end -= 1;
    }
    &description[..end]
}

fn check_str(what: &str, s: &str) -> Result<(), C3dError> {
    if s.len() > 255 {
        return Err(invalid(format!("{what} {s:?} is {} bytes; C3D strings hold at most 255", s.len())));
    }
    Ok(())
}

/// The description of the group called `name` in `groups` (any case), or "".
fn group_description<'g>(groups: &'g [C3dGroup], name: &str) -> &'g str {
    groups.iter().find(|g| g.name.eq_ignore_ascii_case(name)).map_or("", |g| g.description.as_str())
}

/// Builds the parameter section; returns it and the 1-based first data block.
fn parameters(file: &C3dFile, plan: &Plan) -> Result<(Vec<u8>, u16), C3dError> {
    for label in file.point_labels.iter().chain(&file.analog_labels) {
        check_str("label", label)?;
    }
    for d in &file.point_descriptions {
        check_str("description", d)?;
    }
    check_str("POINT:UNITS", &file.point_units)?;
    check_str("MANUFACTURER:SOFTWARE", &file.software)?;

    let n_frames = file.frames.len();
    let mut ps = ParamSection::new();
    ps.group_described(G_POINT, "POINT", group_description(&file.groups, "POINT"));
    ps.int(G_POINT, "USED", plan.n_points as u16)?;
    ps.float(G_POINT, "SCALE", -plan.residual_step)?;
    ps.float(G_POINT, "RATE", file.point_rate_hz)?;
    let data_start_at = ps.int(G_POINT, "DATA_START", 0)?;
    // POINT:FRAMES as an unsigned int16, 65535 meaning "see TRIAL" (the c3d.org frame-count rules;
    // Vicon's layout). c3d.org suggests a float FRAMES from 65535 frames on, but ezc3d 1.7.2 rejects
    // a float FRAMES ("FRAMES parameter is not an INT").
    ps.int(G_POINT, "FRAMES", n_frames.min(SATURATED_FRAMES) as u16)?;
    ps.series("LABELS", &file.point_labels, |ps, name, chunk| ps.strings(G_POINT, name, chunk))?;
    let empty_descriptions;
    let descriptions = if file.point_descriptions.is_empty() {
        empty_descriptions = vec![String::new(); plan.n_points];
        &empty_descriptions
    } else {
        &file.point_descriptions
    };
    ps.series("DESCRIPTIONS", descriptions, |ps, name, chunk| ps.strings(G_POINT, name, chunk))?;
    ps.string(G_POINT, "UNITS", &file.point_units)?;

    ps.group_described(G_ANALOG, "ANALOG", group_description(&file.groups, "ANALOG"));
    ps.int(G_ANALOG, "USED", plan.channels as u16)?;
    ps.float(G_ANALOG, "RATE", if file.analog_rate_hz.is_finite() { file.analog_rate_hz } else { 0.0 })?;
    ps.float(G_ANALOG, "GEN_SCALE", 1.0)?;
    ps.series("LABELS", &file.analog_labels, |ps, name, chunk| ps.strings(G_ANALOG, name, chunk))?;
    ps.series("SCALE", &vec![1.0f32; plan.channels], |ps, name, chunk| ps.floats(G_ANALOG, name, chunk))?;
    ps.series("OFFSET", &vec![0u16; plan.channels], |ps, name, chunk| ps.ints(G_ANALOG, name, chunk))?;
    ps.series("UNITS", &vec!["V"; plan.channels], |ps, name, chunk| ps.strings(G_ANALOG, name, chunk))?;

    // 32-bit frame numbers as two u16 words, low word first.
    let split = |v: u32| [(v & 0xFFFF) as u16, (v >> 16) as u16];
    ps.group_described(G_TRIAL, "TRIAL", group_description(&file.groups, "TRIAL"));
    ps.ints(G_TRIAL, "ACTUAL_START_FIELD", &split(plan.first_frame))?;
    ps.ints(G_TRIAL, "ACTUAL_END_FIELD", &split(plan.last_frame))?;

    ps.group_described(G_MANUFACTURER, "MANUFACTURER", group_description(&file.groups, "MANUFACTURER"));
    ps.string(G_MANUFACTURER, "COMPANY", "mocapd")?;
    ps.string(G_MANUFACTURER, "SOFTWARE", &file.software)?;
    ps.string(G_MANUFACTURER, "VERSION_LABEL", env!("CARGO_PKG_VERSION"))?;
    let has_event_group = file.groups.iter().any(|g| g.name.eq_ignore_ascii_case("EVENT"));
    let write_events = (!file.events.is_empty() || has_event_group) && !file.groups_carry_events();
    if write_events {
        ps.group_described(G_EVENT, "EVENT", group_description(&file.groups, "EVENT"));
        ps.int(G_EVENT, "USED", u16::try_from(file.events.len()).map_err(|_| invalid("more than 65535 events"))?)?;
        let labels: Vec<&str> = file.events.iter().map(|e| e.label.as_str()).collect();
        let contexts: Vec<&str> = file.events.iter().map(|e| e.context.as_str()).collect();
        ps.series("LABELS", &labels, |ps, name, chunk| ps.strings(G_EVENT, name, chunk))?;
        ps.series("CONTEXTS", &contexts, |ps, name, chunk| ps.strings(G_EVENT, name, chunk))?;
        // TIMES is [2, n]: minutes, then seconds within the minute (c3d.org; Vicon's layout).
        let times: Vec<[f32; 2]> = file
            .events
            .iter()
            .map(|e| {
                let minutes = (e.time_s / 60.0).floor();
                [minutes as f32, (e.time_s - 60.0 * minutes) as f32]
            })
            .collect();
        ps.series("TIMES", &times, |ps, name, chunk| {
            let data: Vec<u8> = chunk.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
            ps.record(G_EVENT, name, TYPE_FLOAT, &[2, chunk.len()], &data)
        })?;
    }
    extra_groups(&mut ps, &file.groups, write_events)?;

    let (mut section, blocks) = ps.finish()?;
    // Header block 1, parameters from block 2, data right after them.
    let data_start = 2 + u16::from(blocks);
    section[data_start_at..data_start_at + 2].copy_from_slice(&data_start.to_le_bytes());
    Ok((section, data_start))
}

/// The groups of [`C3dFile::groups`], after the writer's own: parameters the writer manages are
/// skipped, groups of the same name (any case) share an id, new groups take ids from 5.
///
/// With `events_written`, the writer wrote `EVENT` itself (id [`G_EVENT`]): an `EVENT` group in
/// `groups` shares that id and its `USED`, `LABELS`, `CONTEXTS` and `TIMES` are skipped.
fn extra_groups(ps: &mut ParamSection, groups: &[C3dGroup], events_written: bool) -> Result<(), C3dError> {
    let mut ids: Vec<(String, u8)> = WRITER_GROUPS.iter().map(|(n, id)| ((*n).to_string(), *id)).collect();
    if events_written {
        ids.push(("EVENT".to_string(), G_EVENT));
    }
    let event_managed = |group: &str, name: &str| events_written && event_param(group, name);
    for g in groups {
        let name_ok = |what: &str, n: &str| {
            if n.is_empty() || n.len() > 127 || !n.bytes().all(|b| b.is_ascii_graphic()) {
                Err(invalid(format!("{what} {n:?} must be 1-127 printable ASCII characters without spaces")))
            } else {
                Ok(())
            }
        };
        name_ok("group name", &g.name)?;
        let id = match ids.iter().find(|(n, _)| n.eq_ignore_ascii_case(&g.name)) {
            Some((_, id)) => *id,
            None => {
                let id = u8::try_from(ids.len() + 1)
                    .ok()
                    .filter(|&id| id <= 127)
                    .ok_or_else(|| invalid("more than 127 parameter groups"))?;
                ps.group_described(id, &g.name, &g.description);
                ids.push((g.name.clone(), id));
                id
            }
        };
        for p in &g.parameters {
            name_ok("parameter name", &p.name)?;
            if managed(&g.name, &p.name) || event_managed(&g.name, &p.name) {
                continue;
            }
            let count: usize = p.dims.iter().product();
            let (kind, data, len): (i8, Vec<u8>, usize) = match &p.value {
                C3dValue::Char(b) => (TYPE_CHAR, b.clone(), b.len()),
                C3dValue::Byte(b) => (1, b.clone(), b.len()),
                C3dValue::Int(v) => (TYPE_INT, v.iter().flat_map(|x| x.to_le_bytes()).collect(), v.len()),
                C3dValue::Float(v) => (TYPE_FLOAT, v.iter().flat_map(|x| x.to_le_bytes()).collect(), v.len()),
            };
            if len != count {
                return Err(invalid(format!(
                    "parameter {}:{} has {len} values for dimensions {:?}",
                    g.name, p.name, p.dims
                )));
            }
            ps.record_described(id, &p.name, kind, &p.dims, &data, &p.description)?;
        }
    }
    Ok(())
}

fn header(file: &C3dFile, plan: &Plan, data_start: u16) -> [u8; BLOCK] {
    let mut h = [0u8; BLOCK];
    let mut put = |word: usize, bytes: [u8; 2]| h[2 * (word - 1)..2 * word].copy_from_slice(&bytes);
    let frame_word = |v: u32| (v.min(HEADER_FRAME_MAX) as u16).to_le_bytes();
    put(1, [2, KEY]);
    put(2, (plan.n_points as u16).to_le_bytes());
    put(3, ((plan.channels * plan.samples_per_frame) as u16).to_le_bytes());
    put(4, frame_word(plan.first_frame));
    put(5, frame_word(plan.last_frame));
    put(6, 0u16.to_le_bytes()); // no interpolation
    let scale = (-plan.residual_step).to_le_bytes();
    put(7, [scale[0], scale[1]]);
    put(8, [scale[2], scale[3]]);
    put(9, data_start.to_le_bytes());
    put(10, (plan.samples_per_frame as u16).to_le_bytes());
    let rate = file.point_rate_hz.to_le_bytes();
    put(11, [rate[0], rate[1]]);
    put(12, [rate[2], rate[3]]);
    put(148, 0u16.to_le_bytes()); // no label/range section
    put(150, FOUR_CHAR_LABELS.to_le_bytes());
    put(151, (file.header_events.len() as u16).to_le_bytes());
    for (i, e) in file.header_events.iter().enumerate() {
        let at = HEADER_EVENT_TIMES + 4 * i;
        h[at..at + 4].copy_from_slice(&e.time_s.to_le_bytes());
        h[HEADER_EVENT_FLAGS + i] = u8::from(!e.displayed);
        let at = HEADER_EVENT_LABELS + 4 * i;
        let mut label = [b' '; 4];
        label[..e.label.len()].copy_from_slice(e.label.as_bytes());
        h[at..at + 4].copy_from_slice(&label);
    }
    h
}

/// Writes `file` as a C3D file: Intel processor type, float points (`POINT:SCALE` negative), analog
/// data as floats. See the module docs for the layout and the residual quantisation.
///
/// Checks first and writes nothing if the content cannot be stored: frames whose point count differs
/// from the labels, non-finite coordinates or negative residuals of valid points, camera masks with
/// bit 7, an analog rate that is not a whole multiple of the point rate, strings over 255 bytes, more
/// than 65535 points. Flushes `out` at the end.
pub fn write_c3d<W: Write>(mut out: W, file: &C3dFile) -> Result<(), C3dError> {
    let plan = check(file)?;
    let (params, data_start) = parameters(file, &plan)?;
    out.write_all(&header(file, &plan, data_start))?;
    out.write_all(&params)?;

    let step = plan.residual_step;
    let frame_bytes = plan.n_points * 16 + plan.channels * plan.samples_per_frame * 4;
    let mut buf = Vec::with_capacity(frame_bytes);
    let mut written = 0usize;
    for (f, frame) in file.frames.iter().enumerate() {
        buf.clear();
        for sample in frame {
            match sample {
                Some(s) => {
                    for c in s.xyz {
                        buf.extend_from_slice(&c.to_le_bytes());
                    }
                    let residual = (s.residual / step).round().clamp(0.0, 255.0) as u16;
                    let word = (u16::from(s.camera_mask) << 8) | residual;
                    buf.extend_from_slice(&f32::from(word).to_le_bytes());
                }
                None => {
                    buf.extend_from_slice(&[0; 12]);
                    buf.extend_from_slice(&(-1.0f32).to_le_bytes());
                }
            }
        }
        if plan.channels > 0 {
            for v in &file.analog[f] {
                buf.extend_from_slice(&v.to_le_bytes());
            }
        }
        out.write_all(&buf)?;
        written += buf.len();
    }
    // Whole blocks, except after a saturated frame count (see the module docs).
    if file.frames.len() < SATURATED_FRAMES {
        let pad = (BLOCK - written % BLOCK) % BLOCK;
        out.write_all(&vec![0u8; pad])?;
    }
    out.flush()?;
    Ok(())
}

// ------------------------------------------------------------------------------------------------
// Reader
// ------------------------------------------------------------------------------------------------

/// `len` bytes at `offset`, or `Truncated`.
fn bytes_at<'a>(bytes: &'a [u8], offset: usize, len: usize, what: &'static str) -> Result<&'a [u8], C3dError> {
    offset.checked_add(len).and_then(|end| bytes.get(offset..end)).ok_or(C3dError::Truncated { what, offset })
}

fn u8_at(bytes: &[u8], offset: usize, what: &'static str) -> Result<u8, C3dError> {
    bytes.get(offset).copied().ok_or(C3dError::Truncated { what, offset })
}

/// How a file's processor type stores numbers: Intel little-endian IEEE; DEC little-endian 16-bit
/// words and VAX F-floating reals; SGI/MIPS big-endian IEEE.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Codec(Processor);

impl Codec {
    fn u16(self, b: [u8; 2]) -> u16 {
        match self.0 {
            Processor::Intel | Processor::Dec => u16::from_le_bytes(b),
            Processor::Mips => u16::from_be_bytes(b),
        }
    }

    fn i16(self, b: [u8; 2]) -> i16 {
        self.u16(b) as i16
    }

    /// A 4-byte real. DEC's VAX F-floating is two little-endian 16-bit words, the one with the sign,
    /// the 8-bit exponent (bias 128) and the top 7 fraction bits first, with the value `0.1f x 2^(e -
    /// 128)`: swapping the words gives IEEE single's bit layout, whose value `1.f x 2^(e - 127)` is 4
    /// times the VAX one. An exponent of 0 is zero (VAX has no denormals; its "reserved operand", sign
    /// set with exponent 0, reads as NaN).
    fn f32(self, b: [u8; 4]) -> f32 {
        match self.0 {
            Processor::Intel => f32::from_le_bytes(b),
            Processor::Mips => f32::from_be_bytes(b),
            Processor::Dec => {
                let bits = u32::from_le_bytes([b[2], b[3], b[0], b[1]]);
                if bits & 0x7F80_0000 == 0 {
                    if bits & 0x8000_0000 == 0 {
                        0.0
                    } else {
                        f32::NAN
                    }
                } else {
                    f32::from_bits(bits) / 4.0
                }
            }
        }
    }
}

fn u16_at(codec: Codec, bytes: &[u8], offset: usize, what: &'static str) -> Result<u16, C3dError> {
    let b = bytes_at(bytes, offset, 2, what)?;
    Ok(codec.u16([b[0], b[1]]))
}

fn f32_at(codec: Codec, bytes: &[u8], offset: usize, what: &'static str) -> Result<f32, C3dError> {
    let b = bytes_at(bytes, offset, 4, what)?;
    Ok(codec.f32([b[0], b[1], b[2], b[3]]))
}

/// C3D text: trailing spaces and NULs dropped; UTF-8 if valid, else Latin-1.
fn decode_text(raw: &[u8]) -> String {
    let end = raw.iter().rposition(|&b| b != b' ' && b != 0).map_or(0, |i| i + 1);
    let raw = &raw[..end];
    match std::str::from_utf8(raw) {
        Ok(s) => s.to_string(),
        Err(_) => raw.iter().map(|&b| char::from(b)).collect(),
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ParamKind {
    Char,
    Byte,
    Int,
    Float,
}

/// A parameter as found in the file; its data is not interpreted until asked for.
struct RawParam<'a> {
    group_id: u8,
    name: String,
    kind: ParamKind,
    dims: Vec<usize>,
    data: &'a [u8],
    codec: Codec,
    description: String,
}

struct Params<'a> {
    /// (id, name, description) of each group record.
    groups: Vec<(u8, String, String)>,
    params: Vec<RawParam<'a>>,
}

/// A parameter looked up by group and name, with typed accessors that report errors by name.
struct Found<'p, 'a> {
    group: &'static str,
    param: &'p RawParam<'a>,
}

impl Found<'_, '_> {
    fn bad(&self, why: impl Into<String>) -> C3dError {
        C3dError::BadParameter { group: self.group.to_string(), name: self.param.name.clone(), why: why.into() }
    }

    /// Numbers as f64 (int16 signed, byte unsigned, float).
    fn numbers(&self) -> Result<Vec<f64>, C3dError> {
        let d = self.param.data;
        Ok(match self.param.kind {
            ParamKind::Char => return Err(self.bad("is a character parameter, expected numbers")),
            ParamKind::Byte => d.iter().map(|&b| f64::from(b)).collect(),
            ParamKind::Int => d.chunks_exact(2).map(|c| f64::from(self.param.codec.i16([c[0], c[1]]))).collect(),
            ParamKind::Float => {
                d.chunks_exact(4).map(|c| f64::from(self.param.codec.f32([c[0], c[1], c[2], c[3]]))).collect()
            }
        })
    }

    /// Non-negative integers: int16 read as unsigned (counts and block numbers past 32767 exist),
    /// floats that hold whole non-negative values.
    fn unsigned(&self) -> Result<Vec<u32>, C3dError> {
        let d = self.param.data;
        match self.param.kind {
            ParamKind::Int => Ok(d.chunks_exact(2).map(|c| u32::from(self.param.codec.u16([c[0], c[1]]))).collect()),
            ParamKind::Byte => Ok(d.iter().map(|&b| u32::from(b)).collect()),
            ParamKind::Float | ParamKind::Char => self
                .numbers()?
                .into_iter()
                .map(|v| {
                    if v.is_finite() && v >= 0.0 && v <= f64::from(u32::MAX) && v.fract() == 0.0 {
                        Ok(v as u32)
                    } else {
                        Err(self.bad(format!("value {v} is not a whole non-negative number")))
                    }
                })
                .collect(),
        }
    }

    /// `ANALOG:OFFSET` values. int16 offsets are signed unless `ANALOG:FORMAT` is `UNSIGNED`
    /// (c3d.org, ANALOG:OFFSET); either way -32768 reads as +32768, the mid-scale offset of 16-bit
    /// unsigned converters that an int16 cannot hold (sample07_16bitanalog stores it so without
    /// FORMAT; ezc3d reads |offset|). Float offsets (sample13) are taken as they are.
    fn offsets(&self, unsigned: bool) -> Result<Vec<f64>, C3dError> {
        if self.param.kind != ParamKind::Int {
            return self.numbers();
        }
        let codec = self.param.codec;
        let words = self.param.data.chunks_exact(2).map(|c| codec.i16([c[0], c[1]]));
        Ok(words.map(|v| if unsigned || v == i16::MIN { f64::from(v as u16) } else { f64::from(v) }).collect())
    }

    fn first_unsigned(&self) -> Result<Option<u32>, C3dError> {
        Ok(self.unsigned()?.first().copied())
    }

    fn first_number(&self) -> Result<Option<f64>, C3dError> {
        Ok(self.numbers()?.first().copied())
    }

    /// Strings of a character parameter: one of `dims[0]` characters, or `dims[1..]` of them.
    fn strings(&self) -> Result<Vec<String>, C3dError> {
        if self.param.kind != ParamKind::Char {
            return Err(self.bad("is numeric, expected characters"));
        }
        let d = self.param.data;
        if d.is_empty() {
            return Ok(Vec::new());
        }
        Ok(match self.param.dims.as_slice() {
            [] | [_] => vec![decode_text(d)],
            [0, ..] => Vec::new(), // unreachable: a zero dimension means no data
            [width, ..] => d.chunks_exact(*width).map(decode_text).collect(),
        })
    }
}

impl<'a> Params<'a> {
    fn get<'p>(&'p self, group: &'static str, name: &str) -> Option<Found<'p, 'a>> {
        let ids: Vec<u8> =
            self.groups.iter().filter(|(_, g, _)| g.eq_ignore_ascii_case(group)).map(|(id, _, _)| *id).collect();
        self.params
            .iter()
            .find(|p| ids.contains(&p.group_id) && p.name.eq_ignore_ascii_case(name))
            .map(|param| Found { group, param })
    }

    /// `NAME`, `NAME2`, `NAME3`, ... concatenated until `want` items or a missing continuation.
    fn series<T>(
        &self,
        group: &'static str,
        name: &str,
        want: usize,
        mut values: impl FnMut(&Found<'_, 'a>) -> Result<Vec<T>, C3dError>,
    ) -> Result<Vec<T>, C3dError> {
        let mut out = Vec::new();
        let mut i = 1;
        while out.len() < want {
            let full = if i == 1 { name.to_string() } else { format!("{name}{i}") };
            let Some(found) = self.get(group, &full) else { break };
            out.extend(values(&found)?);
            i += 1;
        }
        out.truncate(want);
        Ok(out)
    }
}

/// Parses the parameter records from `start` (the first byte of the parameter section).
fn parse_parameters(bytes: &[u8], start: usize, codec: Codec) -> Result<Params<'_>, C3dError> {
    let mut groups = Vec::new();
    let mut params = Vec::new();
    let mut pos = start + 4;
    // Every record moves `pos` forward by at least 3 bytes, so this ends.
    while let Some(head) = bytes.get(pos..pos.saturating_add(2)) {
        let (name_len, id) = (head[0] as i8, head[1] as i8);
        if name_len == 0 || id == 0 {
            break;
        }
        let n = usize::from(name_len.unsigned_abs());
        let name = decode_text(bytes_at(bytes, pos + 2, n, "parameter name")?);
        let offset_at = pos + 2 + n;
        let offset = u16_at(codec, bytes, offset_at, "parameter record offset")?;
        let body = offset_at + 2;
        // A description, read tolerantly: a record cut short keeps an empty one.
        let description_at = |at: usize| {
            let len = bytes.get(at).map_or(0, |&n| usize::from(n));
            bytes.get(at + 1..at + 1 + len).map(decode_text).unwrap_or_default()
        };
        if id < 0 {
            groups.push((id.unsigned_abs(), name, description_at(body)));
        } else {
            let kind = match u8_at(bytes, body, "parameter type")? as i8 {
                -1 => Some(ParamKind::Char),
                1 => Some(ParamKind::Byte),
                2 => Some(ParamKind::Int),
                4 => Some(ParamKind::Float),
                _ => None, // unknown type: skip this parameter (the offset still leads on)
            };
            if let Some(kind) = kind {
                let ndims = usize::from(u8_at(bytes, body + 1, "parameter dimension count")?);
                let dims: Vec<usize> =
                    bytes_at(bytes, body + 2, ndims, "parameter dimensions")?.iter().map(|&d| usize::from(d)).collect();
                let elem: usize = match kind {
                    ParamKind::Char | ParamKind::Byte => 1,
                    ParamKind::Int => 2,
                    ParamKind::Float => 4,
                };
                let len = dims
                    .iter()
                    .try_fold(elem, |acc, &d| acc.checked_mul(d))
                    .ok_or(C3dError::Truncated { what: "parameter data", offset: body })?;
                let data = bytes_at(bytes, body + 2 + ndims, len, "parameter data")?;
                let description = description_at(body + 2 + ndims + len);
                params.push(RawParam { group_id: id as u8, name, kind, dims, data, codec, description });
            }
        }
        if offset == 0 {
            break;
        }
        pos = offset_at + usize::from(offset);
    }
    Ok(Params { groups, params })
}

/// The header words the reader uses (in the file's processor byte order).
struct Header {
    points: u16,
    analog_per_frame: u16,
    first_frame: u16,
    last_frame: u16,
    scale: f32,
    data_start: u16,
    samples_per_frame: u16,
    rate: f32,
    events: Vec<C3dHeaderEvent>,
    /// Header events declared beyond the 18 the header holds (a damaged header).
    events_declared: usize,
}

/// Byte offsets in the header block of the event times (words 153-188), display flags (bytes from
/// word 189) and labels (words 199-234, 4 characters each).
const HEADER_EVENT_TIMES: usize = 304;
const HEADER_EVENT_FLAGS: usize = 376;
const HEADER_EVENT_LABELS: usize = 396;

impl Header {
    fn parse(h: &[u8], codec: Codec) -> Result<Self, C3dError> {
        let w = |word: usize| u16_at(codec, h, 2 * (word - 1), "header");
        let declared = usize::from(w(151)?);
        let mut events = Vec::new();
        for i in 0..declared.min(HEADER_EVENTS_MAX) {
            let time_s = f32_at(codec, h, HEADER_EVENT_TIMES + 4 * i, "header")?;
            let flag = h.get(HEADER_EVENT_FLAGS + i).copied().unwrap_or(0);
            let label = h.get(HEADER_EVENT_LABELS + 4 * i..HEADER_EVENT_LABELS + 4 * i + 4).unwrap_or(&[]);
            let label = String::from_utf8_lossy(label).trim_end_matches([' ', '\0']).to_string();
            events.push(C3dHeaderEvent { label, time_s, displayed: flag == 0 });
        }
        Ok(Header {
            events,
            events_declared: declared,
            points: w(2)?,
            analog_per_frame: w(3)?,
            first_frame: w(4)?,
            last_frame: w(5)?,
            scale: f32_at(codec, h, 12, "header")?,
            data_start: w(9)?,
            samples_per_frame: w(10)?,
            rate: f32_at(codec, h, 20, "header")?,
        })
    }
}

/// A 32-bit frame number from `TRIAL:ACTUAL_*_FIELD` (two u16 words, low first).
fn trial_field(params: &Params<'_>, name: &'static str) -> Result<Option<u32>, C3dError> {
    let Some(found) = params.get("TRIAL", name) else { return Ok(None) };
    let words = found.unsigned()?;
    Ok(match words.as_slice() {
        [] => None,
        [low] => Some(*low),
        [low, high, ..] => Some(((high & 0xFFFF) << 16) | (low & 0xFFFF)),
    })
}

/// Frame numbering and counts from the header and the parameters.
struct FrameRange {
    /// First frame, 1-based.
    first: u32,
    /// The frame count by the c3d.org rules.
    declared: usize,
    /// The count the header's first/last frame words give.
    header: usize,
}

/// Frame range by the c3d.org rules: `POINT:FRAMES` unless it is 0 (not declared) or 65535 (then
/// `TRIAL`, or `POINT:LONG_FRAMES`); without it the header range, itself extended by `TRIAL` when
/// the header is saturated.
fn frame_range(header: &Header, params: &Params<'_>) -> Result<FrameRange, C3dError> {
    let (first, last) = (u32::from(header.first_frame), u32::from(header.last_frame));
    let header_count = if last >= first { (last - first + 1) as usize } else { 0 };
    let trial = match (trial_field(params, "ACTUAL_START_FIELD")?, trial_field(params, "ACTUAL_END_FIELD")?) {
        (Some(start), Some(end)) => Some((start, if end >= start { (end - start) as usize + 1 } else { 0 })),
        _ => None,
    };
    let long_frames = match params.get("POINT", "LONG_FRAMES") {
        Some(found) => found.first_unsigned()?.map(|n| n as usize),
        None => None,
    };
    let beyond_header = trial.map(|(_, n)| n).filter(|&n| n > 0).or(long_frames);
    let frames = match params.get("POINT", "FRAMES") {
        Some(found) => found.first_unsigned()?.map(|n| n as usize),
        None => None,
    };
    let declared = match frames {
        Some(SATURATED_FRAMES) => beyond_header.unwrap_or(SATURATED_FRAMES),
        Some(n) if n > 0 => n,
        _ if last == HEADER_FRAME_MAX => beyond_header.map_or(header_count, |n| n.max(header_count)),
        _ => header_count,
    };
    let first = match trial {
        Some((start, _)) if first == HEADER_FRAME_MAX && start > 0 => start,
        _ => first.max(1),
    };
    Ok(FrameRange { first, declared, header: header_count })
}

/// A point or channel count (`*:USED`): at most 65535, like the header word it mirrors. (A float
/// `USED` could claim billions, and labels are allocated before the data size is checked.)
fn count(found: &Found<'_, '_>, value: Option<u32>) -> Result<Option<usize>, C3dError> {
    match value {
        Some(n) if n > u32::from(u16::MAX) => Err(found.bad(format!("{n} is more than the 65535 C3D allows"))),
        n => Ok(n.map(|n| n as usize)),
    }
}

/// Reads a C3D file from its bytes.
///
/// Intel, DEC and SGI/MIPS processor types. Parameters are
/// preferred over the header where both exist (`POINT:USED`, `POINT:SCALE`, `POINT:RATE`,
/// `ANALOG:USED`, `POINT:FRAMES`), as ezc3d does; the header gives the data block and the first
/// frame number. When the data cannot hold the `POINT:FRAMES` count but holds the header's range,
/// the header's range is used; when neither fits, the whole frames the data holds, with a note.
/// Malformed input gives an error, never a panic.
pub fn read_c3d(bytes: &[u8]) -> Result<C3dFile, C3dError> {
    let header_block = bytes_at(bytes, 0, BLOCK, "header block")?;
    if header_block[1] != KEY {
        return Err(C3dError::BadKey { found: header_block[1] });
    }
    let param_block = usize::from(header_block[0]);
    if param_block < 2 {
        return Err(C3dError::BadHeader(format!(
            "byte 1 puts the parameter section in block {param_block}; it must be block 2 or later"
        )));
    }
    let param_start = (param_block - 1) * BLOCK;
    let code = u8_at(bytes, param_start + 3, "parameter section header")?;
    let processor = Processor::from_code(code).ok_or(C3dError::BadProcessor(code))?;
    let codec = Codec(processor);
    let header = Header::parse(header_block, codec)?;
    let params = parse_parameters(bytes, param_start, codec)?;

    // Points.
    let n_points = match params.get("POINT", "USED") {
        Some(found) => count(&found, found.first_unsigned()?)?.unwrap_or(usize::from(header.points)),
        None => usize::from(header.points),
    };
    let scale = match params.get("POINT", "SCALE") {
        Some(found) => found.first_number()?.map_or(header.scale, |v| v as f32),
        None => header.scale,
    };
    if !scale.is_finite() {
        return Err(C3dError::BadHeader(format!("point scale {scale} is not a finite number")));
    }
    let point_rate_hz = match params.get("POINT", "RATE") {
        Some(found) => found.first_number()?.map_or(header.rate, |v| v as f32),
        None => header.rate,
    };
    let strings = |f: &Found<'_, '_>| f.strings();
    let mut point_labels = params.series("POINT", "LABELS", n_points, strings)?;
    point_labels.resize(n_points, String::new());
    let mut point_descriptions = params.series("POINT", "DESCRIPTIONS", n_points, strings)?;
    point_descriptions.resize(n_points, String::new());
    let point_units = match params.get("POINT", "UNITS") {
        Some(found) => found.strings()?.into_iter().next().unwrap_or_default(),
        None => String::new(),
    };
    let software = match params.get("MANUFACTURER", "SOFTWARE") {
        Some(found) => found.strings().ok().and_then(|s| s.into_iter().next()).unwrap_or_default(),
        None => String::new(),
    };

    // Analog channels.
    let channels = match params.get("ANALOG", "USED") {
        Some(found) => count(&found, found.first_unsigned()?)?,
        None => None,
    }
    .unwrap_or_else(|| match header.samples_per_frame {
        0 => 0,
        spf => usize::from(header.analog_per_frame / spf),
    });
    let samples_per_frame = match (channels, header.samples_per_frame) {
        (0, _) => 0,
        (_, 0) => usize::from(header.analog_per_frame) / channels,
        (_, spf) => usize::from(spf),
    };
    if channels > 0 && samples_per_frame == 0 {
        return Err(C3dError::BadHeader(format!(
            "ANALOG:USED gives {channels} channels but the header gives no analog samples per frame"
        )));
    }
    let analog_rate_hz = match params.get("ANALOG", "RATE") {
        Some(found) => found.first_number()?.map(|v| v as f32),
        None => None,
    }
    .unwrap_or(point_rate_hz * samples_per_frame as f32);
    let mut analog_labels = params.series("ANALOG", "LABELS", channels, strings)?;
    analog_labels.resize(channels, String::new());
    let numbers = |f: &Found<'_, '_>| f.numbers();
    let mut analog_scale = params.series("ANALOG", "SCALE", channels, numbers)?;
    analog_scale.resize(channels, 1.0);
    let unsigned_format = match params.get("ANALOG", "FORMAT") {
        Some(found) => found.strings()?.first().is_some_and(|s| s.eq_ignore_ascii_case("UNSIGNED")),
        None => false,
    };
    let mut analog_offset = params.series("ANALOG", "OFFSET", channels, |f| f.offsets(unsigned_format))?;
    analog_offset.resize(channels, 0.0);
    let gen_scale = match params.get("ANALOG", "GEN_SCALE") {
        Some(found) => found.first_number()?.unwrap_or(1.0),
        None => 1.0,
    };

    // Data.
    let range = frame_range(&header, &params)?;
    let first_frame = range.first;
    let data_block = match header.data_start {
        0 => match params.get("POINT", "DATA_START") {
            Some(found) => found.first_unsigned()?.unwrap_or(0) as usize,
            None => 0,
        },
        block => usize::from(block),
    };
    if data_block == 0 {
        return Err(C3dError::BadHeader("the data start block is 0".into()));
    }
    let is_float = scale < 0.0;
    let (point_size, analog_size) = if is_float { (16, 4) } else { (8, 2) };
    let analog_values = channels * samples_per_frame;
    let stride = n_points
        .checked_mul(point_size)
        .and_then(|p| analog_values.checked_mul(analog_size).and_then(|a| p.checked_add(a)))
        .ok_or_else(|| C3dError::BadHeader("frame size overflows".into()))?;
    let data_offset = (data_block - 1) * BLOCK;
    let fits = |n: usize| {
        n.checked_mul(stride).and_then(|len| len.checked_add(data_offset)).is_some_and(|end| end <= bytes.len())
    };
    // A POINT:FRAMES that the data cannot hold, where the header's range fits, is taken as wrong
    // (sample13_Phoenix_Dance says 500 frames and holds the header's 499). When neither fits, the whole
    // frames the data holds are read and the shortfall noted (sample27_kyowadengyo: the header says
    // 152 frames of 11 points, POINT:USED 12 points, and the data holds 145 frames of 12, which is what
    // ezc3d reads): a file cut short keeps every frame it has.
    let mut notes = Vec::new();
    let n_frames = if fits(range.declared) {
        range.declared
    } else if fits(range.header) {
        range.header
    } else if stride > 0 && range.declared > 0 {
        let mut held = bytes.len().saturating_sub(data_offset) / stride;
        // Frames of nothing but zero bytes at the end are block padding, not data.
        while held > 0 && bytes[data_offset + (held - 1) * stride..data_offset + held * stride].iter().all(|&b| b == 0)
        {
            held -= 1;
        }
        if held == 0 {
            return Err(C3dError::Truncated { what: "point and analog data", offset: data_offset });
        }
        notes.push(format!(
            "the file declares {} frames (the header's range: {}) but its data holds {held} whole frames of \
             {n_points} points and {analog_values} analog values: read those {held}",
            range.declared, range.header
        ));
        held
    } else {
        range.declared
    };

    let mut frames = Vec::new();
    let mut analog = Vec::new();
    if stride == 0 {
        if n_frames > MAX_EMPTY_FRAMES {
            return Err(C3dError::BadHeader(format!("{n_frames} frames that hold no points and no analog data")));
        }
        frames = vec![Vec::new(); n_frames];
    } else {
        let len = n_frames.checked_mul(stride).ok_or(C3dError::Truncated { what: "data", offset: data_offset })?;
        let data = bytes_at(bytes, data_offset, len, "point and analog data")?;
        let abs_scale = scale.abs();
        frames.reserve_exact(n_frames);
        if channels > 0 {
            analog.reserve_exact(n_frames);
        }
        for frame in data.chunks_exact(stride) {
            let mut points = Vec::with_capacity(n_points);
            for p in 0..n_points {
                let at = p * point_size;
                points.push(if is_float {
                    let w = f32_at(codec, frame, at + 12, "point")?;
                    let xyz = [
                        f32_at(codec, frame, at, "point")?,
                        f32_at(codec, frame, at + 4, "point")?,
                        f32_at(codec, frame, at + 8, "point")?,
                    ];
                    // A negative (or NaN) 4th word marks an invalid point; so do NaN coordinates,
                    // which Vicon writes for missing points with a 4th word of 0.
                    if w >= 0.0 && xyz.iter().all(|c| c.is_finite()) {
                        let word = w as i32;
                        Some(PointSample {
                            xyz,
                            residual: (word & 0xFF) as f32 * abs_scale,
                            camera_mask: ((word >> 8) & 0x7F) as u8,
                        })
                    } else {
                        None
                    }
                } else {
                    let i16_at = |off: usize| u16_at(codec, frame, at + off, "point").map(|v| v as i16);
                    let w = i16_at(6)?;
                    if w >= 0 {
                        Some(PointSample {
                            xyz: [
                                f32::from(i16_at(0)?) * scale,
                                f32::from(i16_at(2)?) * scale,
                                f32::from(i16_at(4)?) * scale,
                            ],
                            residual: f32::from(w & 0xFF) * abs_scale,
                            camera_mask: ((w >> 8) & 0x7F) as u8,
                        })
                    } else {
                        None
                    }
                });
            }
            frames.push(points);
            if channels > 0 {
                let base = n_points * point_size;
                let mut values = Vec::with_capacity(analog_values);
                for i in 0..analog_values {
                    let at = base + i * analog_size;
                    let raw = if is_float {
                        f64::from(f32_at(codec, frame, at, "analog sample")?)
                    } else {
                        let v = u16_at(codec, frame, at, "analog sample")?;
                        if unsigned_format {
                            f64::from(v)
                        } else {
                            f64::from(v as i16)
                        }
                    };
                    let c = i % channels;
                    values.push(((raw - analog_offset[c]) * analog_scale[c] * gen_scale) as f32);
                }
                analog.push(values);
            }
        }
    }

    let (events, events_exact) = read_events(&params).unwrap_or_default();
    if header.events_declared > HEADER_EVENTS_MAX {
        notes.push(format!(
            "the header declares {} events; it holds at most {HEADER_EVENTS_MAX}, so the first {HEADER_EVENTS_MAX} were read",
            header.events_declared
        ));
    }
    let groups = kept_groups(&params, events_exact);
    Ok(C3dFile {
        point_labels,
        point_descriptions,
        point_rate_hz,
        point_units,
        first_frame,
        frames,
        analog_labels,
        analog_rate_hz,
        analog,
        processor,
        software,
        events,
        header_events: header.events,
        notes,
        groups,
    })
}

/// Every group with its parameters that [`managed`] does not cover (see [`C3dFile::groups`]).
/// Groups of the same name (any case) are merged; parameters of a group id without a group record
/// are dropped.
///
/// With `events_exact` (the `EVENT` group's events read whole: [`read_events`]), `EVENT:USED`,
/// `LABELS`, `CONTEXTS` and `TIMES` are left out too: [`C3dFile::events`] carries them.
fn kept_groups(params: &Params<'_>, events_exact: bool) -> Vec<C3dGroup> {
    let mut out: Vec<C3dGroup> = Vec::new();
    for (id, gname, description) in &params.groups {
        let parameters: Vec<C3dParameter> = params
            .params
            .iter()
            .filter(|p| p.group_id == *id && !managed(gname, &p.name) && !(events_exact && event_param(gname, &p.name)))
            .map(|p| {
                let codec = p.codec;
                let value = match p.kind {
                    ParamKind::Char => C3dValue::Char(p.data.to_vec()),
                    ParamKind::Byte => C3dValue::Byte(p.data.to_vec()),
                    ParamKind::Int => C3dValue::Int(p.data.chunks_exact(2).map(|c| codec.i16([c[0], c[1]])).collect()),
                    ParamKind::Float => {
                        C3dValue::Float(p.data.chunks_exact(4).map(|c| codec.f32([c[0], c[1], c[2], c[3]])).collect())
                    }
                };
                C3dParameter { name: p.name.clone(), description: p.description.clone(), dims: p.dims.clone(), value }
            })
            .collect();
        if let Some(g) = out.iter_mut().find(|g| g.name.eq_ignore_ascii_case(gname)) {
            g.parameters.extend(parameters);
            continue;
        }
        let writer_group = WRITER_GROUPS.iter().any(|(n, _)| n.eq_ignore_ascii_case(gname))
            || (events_exact && gname.eq_ignore_ascii_case("EVENT"));
        if writer_group && parameters.is_empty() {
            continue;
        }
        out.push(C3dGroup { name: gname.clone(), description: description.clone(), parameters });
    }
    out
}

/// Whether `GROUP:NAME` is one of the `EVENT` parameters [`C3dFile::events`] stands for (`USED`,
/// `LABELS`, `CONTEXTS`, `TIMES`, and continuations such as `LABELS2`).
fn event_param(group: &str, name: &str) -> bool {
    let base = name.trim_end_matches(|c: char| c.is_ascii_digit());
    group.eq_ignore_ascii_case("EVENT")
        && ["USED", "LABELS", "CONTEXTS", "TIMES"]
            .iter()
            .any(|n| n.eq_ignore_ascii_case(base) || n.eq_ignore_ascii_case(name))
}

/// The `EVENT` group's events and whether they were read whole (`USED` labels, `2 x USED` times, and
/// `USED` or no contexts: then the writer can write the same parameters back from them); `None` when
/// the group is absent or malformed.
fn read_events(params: &Params<'_>) -> Option<(Vec<C3dEvent>, bool)> {
    let used = params.get("EVENT", "USED")?.first_unsigned().ok()?? as usize;
    let labels = params.series("EVENT", "LABELS", used, |f| f.strings()).ok()?;
    let contexts = params.series("EVENT", "CONTEXTS", used, |f| f.strings()).unwrap_or_default();
    let times = params.get("EVENT", "TIMES")?.numbers().ok()?;
    let exact = labels.len() == used && times.len() == 2 * used && (contexts.is_empty() || contexts.len() == used);
    let events: Vec<C3dEvent> = (0..used.min(labels.len()).min(times.len() / 2))
        .map(|i| C3dEvent {
            label: labels[i].trim().to_string(),
            context: contexts.get(i).map(|c| c.trim().to_string()).unwrap_or_default(),
            time_s: times[2 * i] * 60.0 + times[2 * i + 1],
        })
        .collect();
    Some((events, exact))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    use crate::formats::XorShift;

    /// A file with every feature: labels, descriptions, invalid points, residuals on the 0.01 step,
    /// camera masks, analog channels at 4x the point rate.
    fn synthetic(n_points: usize, n_frames: usize, seed: u64) -> C3dFile {
        let mut rng = XorShift(seed);
        let frames = (0..n_frames)
            .map(|f| {
                (0..n_points)
                    .map(|p| {
                        if (f + 3 * p) % 11 == 0 || rng.below(20) == 0 {
                            return None;
                        }
                        Some(PointSample {
                            xyz: [
                                (rng.unit() - 0.5) * 4000.0,
                                (rng.unit() - 0.5) * 3000.0 + p as f32,
                                rng.unit() * 2000.0,
                            ],
                            // k x 0.01 with k up to 200: the writer picks the 0.01 step.
                            residual: (rng.below(201) as f32) * 0.01,
                            camera_mask: rng.below(128) as u8,
                        })
                    })
                    .collect()
            })
            .collect();
        let channels = 3;
        C3dFile {
            point_labels: (0..n_points)
                .map(|p| if p == 1 { "LONG_LABEL_NAME".into() } else { format!("M{p:03}") })
                .collect(),
            point_descriptions: (0..n_points).map(|p| format!("marker {p}")).collect(),
            point_rate_hz: 120.0,
            point_units: "mm".into(),
            first_frame: 7,
            frames,
            analog_labels: (0..channels).map(|c| format!("EMG{c}")).collect(),
            analog_rate_hz: 480.0,
            analog: (0..n_frames).map(|_| (0..4 * channels).map(|_| (rng.unit() - 0.5) * 10.0).collect()).collect(),
            processor: Processor::Intel,
            software: "mocapd test".into(),
            events: Vec::new(),
            header_events: Vec::new(),
            notes: Vec::new(),
            groups: Vec::new(),
        }
    }

    fn write(file: &C3dFile) -> Vec<u8> {
        let mut out = Vec::new();
        write_c3d(&mut out, file).unwrap();
        out
    }

    fn word(bytes: &[u8], word: usize) -> u16 {
        u16::from_le_bytes([bytes[2 * (word - 1)], bytes[2 * (word - 1) + 1]])
    }

    fn f32_le(bytes: &[u8], at: usize) -> f32 {
        f32::from_le_bytes(bytes[at..at + 4].try_into().unwrap())
    }

    #[test]
    fn formats_c3d_round_trip_is_exact() {
        let file = synthetic(12, 500, 1);
        assert!(file.frames.iter().flatten().any(Option::is_none));
        let back = read_c3d(&write(&file)).unwrap();
        assert_eq!(back, file);
    }

    #[test]
    fn formats_c3d_round_trip_without_analog_or_descriptions() {
        let mut file = synthetic(5, 40, 2);
        file.analog_labels.clear();
        file.analog.clear();
        file.analog_rate_hz = 0.0;
        file.point_descriptions.clear();
        let back = read_c3d(&write(&file)).unwrap();
        assert_eq!(back.point_descriptions, vec![String::new(); 5]);
        file.point_descriptions = back.point_descriptions.clone();
        assert_eq!(back, file);
    }

    #[test]
    fn formats_c3d_round_trip_past_65535_frames() {
        let mut file = synthetic(2, 70_000, 3);
        file.first_frame = 3;
        let bytes = write(&file);
        assert_eq!(word(&bytes, 4), 3);
        assert_eq!(word(&bytes, 5), 0xFFFF, "header last frame saturates");
        let params = parse_parameters(&bytes, BLOCK, Codec(Processor::Intel)).unwrap();
        let end = params.get("TRIAL", "ACTUAL_END_FIELD").unwrap().unsigned().unwrap();
        assert_eq!(end, vec![70_002 & 0xFFFF, 70_002 >> 16]);
        let frames = params.get("POINT", "FRAMES").unwrap();
        assert_eq!(frames.param.kind, ParamKind::Int);
        assert_eq!(frames.first_unsigned().unwrap(), Some(65_535), "saturated: see TRIAL");
        let data_start = (usize::from(word(&bytes, 9)) - 1) * BLOCK;
        assert_eq!(bytes.len(), data_start + 70_000 * (2 * 16 + 12 * 4), "no padding after a saturated count");
        assert_eq!(read_c3d(&bytes).unwrap(), file);

        // A first frame past the header's range too.
        file.first_frame = 100_000;
        file.frames.truncate(10);
        file.analog.truncate(10);
        let bytes = write(&file);
        assert_eq!((word(&bytes, 4), word(&bytes, 5)), (0xFFFF, 0xFFFF));
        assert_eq!(read_c3d(&bytes).unwrap(), file);
    }

    #[test]
    fn formats_c3d_round_trip_empty_file() {
        let file = C3dFile { point_rate_hz: 100.0, ..C3dFile::default() };
        let bytes = write(&file);
        assert_eq!((word(&bytes, 4), word(&bytes, 5)), (1, 0));
        assert_eq!(read_c3d(&bytes).unwrap(), file);
        let mut two = file.clone();
        two.point_labels = vec!["A".into(), "B".into()];
        two.point_descriptions = vec![String::new(); 2];
        assert_eq!(read_c3d(&write(&two)).unwrap(), two);
    }

    /// Overwrites the value of an int16 scalar parameter in a written file.
    fn patch_int(bytes: &mut [u8], group: &'static str, name: &str, value: u16) {
        let params = parse_parameters(bytes, BLOCK, Codec(Processor::Intel)).unwrap();
        let found = params.get(group, name).unwrap();
        assert_eq!(found.param.kind, ParamKind::Int);
        let at = found.param.data.as_ptr() as usize - bytes.as_ptr() as usize;
        bytes[at..at + 2].copy_from_slice(&value.to_le_bytes());
    }

    #[test]
    fn formats_c3d_frame_count_follows_point_frames_then_the_header() {
        let file = synthetic(3, 30, 8);
        let bytes = write(&file);
        // A header range that disagrees (raw-data range of a cropped file): POINT:FRAMES wins.
        let mut cropped = bytes.clone();
        cropped[8..10].copy_from_slice(&20u16.to_le_bytes());
        assert_eq!(read_c3d(&cropped).unwrap().frames.len(), 30);
        // POINT:FRAMES that the data cannot hold, the header's range fits: the header wins.
        let mut wrong = bytes.clone();
        patch_int(&mut wrong, "POINT", "FRAMES", 200);
        assert_eq!(read_c3d(&wrong).unwrap(), file);
        // FRAMES 0 (undeclared): the header.
        let mut undeclared = bytes.clone();
        patch_int(&mut undeclared, "POINT", "FRAMES", 0);
        assert_eq!(read_c3d(&undeclared).unwrap(), file);
        // Neither fits: the whole frames the data holds (not the zero padding after them), noted.
        let mut both = wrong.clone();
        both[8..10].copy_from_slice(&40u16.to_le_bytes());
        let short = read_c3d(&both).unwrap();
        assert_eq!(short.frames, file.frames);
        assert_eq!(short.notes.len(), 1, "{:?}", short.notes);
        assert!(short.notes[0].contains("holds 30 whole frames"), "{:?}", short.notes);
    }

    #[test]
    fn formats_c3d_nan_coordinates_read_as_invalid() {
        let file = synthetic(2, 3, 9);
        let mut bytes = write(&file);
        let at = (usize::from(word(&bytes, 9)) - 1) * BLOCK;
        // Vicon style: NaN coordinates, 4th word 0.
        for k in 0..3 {
            bytes[at + 4 * k..at + 4 * k + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        }
        bytes[at + 12..at + 16].copy_from_slice(&0f32.to_le_bytes());
        assert_eq!(read_c3d(&bytes).unwrap().frames[0][0], None);
    }

    #[test]
    fn formats_c3d_more_than_255_labels_use_labels2() {
        let file = C3dFile {
            point_labels: (0..600).map(|p| format!("P{p}")).collect(),
            point_descriptions: (0..600).map(|p| format!("point number {p}")).collect(),
            point_rate_hz: 60.0,
            frames: (0..3)
                .map(|f| {
                    (0..600)
                        .map(|p| {
                            (p % 5 != f).then_some(PointSample {
                                xyz: [p as f32, f as f32, -1.5],
                                residual: 0.5,
                                camera_mask: 1,
                            })
                        })
                        .collect()
                })
                .collect(),
            ..C3dFile::default()
        };
        let bytes = write(&file);
        let params = parse_parameters(&bytes, BLOCK, Codec(Processor::Intel)).unwrap();
        for (name, n) in [("LABELS", 255), ("LABELS2", 255), ("LABELS3", 90), ("DESCRIPTIONS3", 90)] {
            assert_eq!(params.get("POINT", name).unwrap().strings().unwrap().len(), n, "{name}");
        }
        assert!(params.get("POINT", "LABELS4").is_none());
        assert_eq!(read_c3d(&bytes).unwrap(), file);
    }

    #[test]
    fn formats_c3d_header_matches_documented_layout() {
        let file = synthetic(12, 30, 4);
        let bytes = write(&file);
        assert_eq!(bytes.len() % BLOCK, 0);
        assert_eq!(bytes[0], 2, "parameters start in block 2");
        assert_eq!(bytes[1], 0x50, "key");
        assert_eq!(word(&bytes, 2), 12, "points");
        assert_eq!(word(&bytes, 3), 3 * 4, "analog measurements per frame");
        assert_eq!((word(&bytes, 4), word(&bytes, 5)), (7, 36), "1-based first and last frame");
        let scale = f32_le(&bytes, 12);
        assert!(scale < 0.0, "float data");
        assert_eq!(scale.to_bits(), (-0.01f32).to_bits(), "residual step 0.01");
        assert_eq!(word(&bytes, 10), 4, "analog samples per frame");
        assert_eq!(f32_le(&bytes, 20).to_bits(), 120.0f32.to_bits());
        assert_eq!(word(&bytes, 148), 0);
        assert_eq!(word(&bytes, 150), 0x3039);
        assert_eq!(word(&bytes, 151), 0, "no events");

        // Parameter section: byte 3 = 84 (Intel), block count, DATA_START agrees with the header.
        assert_eq!(&bytes[BLOCK..BLOCK + 2], &[1, 0x50]);
        assert_eq!(bytes[BLOCK + 3], 84);
        let data_start = usize::from(word(&bytes, 9));
        assert_eq!(data_start, 2 + usize::from(bytes[BLOCK + 2]));
        let params = parse_parameters(&bytes, BLOCK, Codec(Processor::Intel)).unwrap();
        assert_eq!(params.get("POINT", "DATA_START").unwrap().first_unsigned().unwrap(), Some(data_start as u32));
        assert_eq!(params.get("POINT", "USED").unwrap().param.kind, ParamKind::Int);
        let labels = params.get("POINT", "LABELS").unwrap();
        assert_eq!(labels.param.dims, vec![15, 12], "fixed width = longest label");
        assert_eq!(&labels.param.data[..15], b"M000           ", "space padded");
        let names = |g: &str| -> Vec<String> {
            let id = params.groups.iter().find(|(_, n, _)| n == g).unwrap().0;
            params.params.iter().filter(|p| p.group_id == id).map(|p| p.name.clone()).collect()
        };
        assert_eq!(
            names("POINT"),
            ["USED", "SCALE", "RATE", "DATA_START", "FRAMES", "LABELS", "DESCRIPTIONS", "UNITS"]
        );
        assert_eq!(names("ANALOG"), ["USED", "RATE", "GEN_SCALE", "LABELS", "SCALE", "OFFSET", "UNITS"]);
        assert_eq!(names("TRIAL"), ["ACTUAL_START_FIELD", "ACTUAL_END_FIELD"]);
        assert_eq!(names("MANUFACTURER"), ["COMPANY", "SOFTWARE", "VERSION_LABEL"]);
        let company = params.get("MANUFACTURER", "COMPANY").unwrap().strings().unwrap();
        assert_eq!(company, ["mocapd"]);

        // First point of the first frame, right at the data block.
        let at = (data_start - 1) * BLOCK;
        let p = file.frames[0].iter().position(Option::is_some).unwrap();
        let s = file.frames[0][p].unwrap();
        let at = at + 16 * p;
        assert_eq!(f32_le(&bytes, at).to_bits(), s.xyz[0].to_bits());
        let fourth = f32_le(&bytes, at + 12);
        let k = (s.residual / 0.01).round() as u16;
        assert_eq!(fourth.to_bits(), f32::from((u16::from(s.camera_mask) << 8) | k).to_bits());
    }

    #[test]
    fn formats_c3d_fourth_word_packs_mask_high_residual_low() {
        let step = residual_step_for(255.0 * 0.083_333_336);
        assert_eq!(step.to_bits(), 0.1f32.to_bits());
        let file = C3dFile {
            point_labels: vec!["A".into(), "B".into()],
            point_rate_hz: 50.0,
            frames: vec![vec![Some(PointSample { xyz: [1.0, 2.0, 3.0], residual: 1.6, camera_mask: 62 }), None]],
            ..C3dFile::default()
        };
        let bytes = write(&file);
        let at = (usize::from(word(&bytes, 9)) - 1) * BLOCK;
        // 1.6 / 0.01 = 160 in the low byte, 62 in the high byte: 62 * 256 + 160.
        assert_eq!(f32_le(&bytes, at + 12).to_bits(), 16032.0f32.to_bits());
        // Invalid point: zeros and -1.0.
        assert_eq!(&bytes[at + 16..at + 28], &[0u8; 12]);
        assert_eq!(f32_le(&bytes, at + 28).to_bits(), (-1.0f32).to_bits());
        let back = read_c3d(&bytes).unwrap();
        assert_eq!(back.frames[0][0].unwrap().camera_mask, 62);
        assert!((back.frames[0][0].unwrap().residual - 1.6).abs() < 1e-6);
        assert_eq!(back.frames[0][1], None);
    }

    #[test]
    fn formats_c3d_residual_step_is_a_1_2_5_step_covering_the_largest_residual() {
        for (max, step) in
            [(0.0, 1e-6f32), (0.000_255, 1e-6), (0.5, 2e-3), (2.0, 1e-2), (2.55, 1e-2), (2.56, 2e-2), (30.0, 0.2)]
        {
            assert_eq!(residual_step_for(max).to_bits(), step.to_bits(), "max residual {max}");
        }
        assert_eq!(residual_step_for(1e12).to_bits(), 5e6f32.to_bits(), "largest step; residuals clamp");
        // Residuals beyond 255 steps clamp; a lone outlier sets the step.
        let file = C3dFile {
            point_labels: vec!["A".into(), "B".into()],
            point_rate_hz: 50.0,
            frames: vec![vec![
                Some(PointSample { xyz: [0.0; 3], residual: 30.0, camera_mask: 0 }),
                Some(PointSample { xyz: [0.0; 3], residual: 0.3, camera_mask: 0 }),
            ]],
            ..C3dFile::default()
        };
        let back = read_c3d(&write(&file)).unwrap();
        assert!((back.frames[0][0].unwrap().residual - 30.0).abs() < 1e-4);
        assert!((back.frames[0][1].unwrap().residual - 0.4).abs() < 1e-6, "0.3 rounds to 2 steps of 0.2");
    }

    #[test]
    fn formats_c3d_writer_rejects_what_c3d_cannot_hold() {
        let good = synthetic(3, 4, 5);
        let reject = |f: &dyn Fn(&mut C3dFile), needle: &str| {
            let mut file = good.clone();
            f(&mut file);
            let mut out = Vec::new();
            match write_c3d(&mut out, &file) {
                Err(C3dError::InvalidInput(msg)) => assert!(msg.contains(needle), "{msg:?} lacks {needle:?}"),
                other => panic!("expected InvalidInput({needle}), got {other:?}"),
            }
            assert!(out.is_empty(), "nothing written on error");
        };
        reject(&|f| f.frames[2].pop().map(|_| ()).unwrap(), "frame 2 has 2 points");
        reject(
            &|f| f.frames[1][0] = Some(PointSample { xyz: [f32::NAN, 0.0, 0.0], residual: 0.0, camera_mask: 0 }),
            "not finite",
        );
        reject(&|f| f.frames[1][0] = Some(PointSample { xyz: [0.0; 3], residual: -1.0, camera_mask: 0 }), "residual");
        reject(&|f| f.frames[1][0] = Some(PointSample { xyz: [0.0; 3], residual: 0.0, camera_mask: 0x80 }), "bit 7");
        reject(&|f| f.analog_rate_hz = 500.0, "whole multiple");
        reject(&|f| f.analog[3].pop().map(|_| ()).unwrap(), "frame 3 has 11 analog values");
        reject(&|f| f.point_rate_hz = 0.0, "point rate");
        reject(&|f| f.first_frame = 0, "1-based");
        reject(&|f| f.point_labels[0] = "x".repeat(256), "255");
        reject(&|f| f.point_descriptions.truncate(1), "descriptions");
    }

    #[test]
    fn formats_c3d_reader_errors_are_specific() {
        let bytes = write(&synthetic(4, 20, 6));
        assert!(matches!(read_c3d(&[]), Err(C3dError::Truncated { what: "header block", offset: 0 })));
        let mut bad = bytes.clone();
        bad[1] = 0x51;
        assert!(matches!(read_c3d(&bad), Err(C3dError::BadKey { found: 0x51 })));
        let mut bad = bytes.clone();
        bad[0] = 1;
        assert!(matches!(read_c3d(&bad), Err(C3dError::BadHeader(_))));
        let mut bad = bytes.clone();
        bad[BLOCK + 3] = 7;
        assert!(matches!(read_c3d(&bad), Err(C3dError::BadProcessor(7))));
        // A file cut short keeps the frames it has, and says so.
        let cut = &bytes[..bytes.len() - BLOCK];
        let short = read_c3d(cut).unwrap();
        let full = read_c3d(&bytes).unwrap();
        assert!(!short.frames.is_empty() && short.frames.len() < full.frames.len());
        assert_eq!(short.frames[..], full.frames[..short.frames.len()]);
        assert!(short.notes[0].contains("whole frames"), "{:?}", short.notes);
        // Cut inside the first frame: nothing to read, an error.
        let data_start = usize::from(u16::from_le_bytes([bytes[16], bytes[17]]) - 1) * BLOCK;
        match read_c3d(&bytes[..data_start + 3]) {
            Err(C3dError::Truncated { what, .. }) => assert_eq!(what, "point and analog data"),
            r => panic!("{:?}", r.map(|f| f.frames.len())),
        }
        let mut bad = bytes.clone();
        let params = parse_parameters(&bytes, BLOCK, Codec(Processor::Intel)).unwrap();
        let units = params.get("POINT", "UNITS").unwrap().param.data.as_ptr() as usize - bytes.as_ptr() as usize;
        // Turn POINT:UNITS numeric: its type byte sits 2 + ndims bytes before its data.
        bad[units - 3] = 2;
        match read_c3d(&bad) {
            Err(e @ C3dError::BadParameter { .. }) => {
                assert!(e.to_string().starts_with("bad C3D parameter POINT:UNITS"), "{e}")
            }
            r => panic!("{r:?}"),
        }
    }

    #[test]
    fn formats_c3d_float_used_cannot_claim_billions_of_points() {
        // POINT:USED turned into a float parameter of 4e9 (same byte size as int16 + 2).
        let mut file = synthetic(2, 2, 10);
        file.point_labels[0] = "ABCDEFGHIJKLMNO".into();
        let bytes = write(&file);
        let params = parse_parameters(&bytes, BLOCK, Codec(Processor::Intel)).unwrap();
        let used = params.get("POINT", "USED").unwrap().param.data.as_ptr() as usize - bytes.as_ptr() as usize;
        // Rebuild the section by hand: name, offset +2, type 4, the float, then everything after.
        let record = used - 2 - 2 - 4 - 2; // [len, id, "USED", offset(2), type, ndims]
        assert_eq!(&bytes[record + 2..record + 6], b"USED");
        let mut out = bytes[..record].to_vec();
        out.extend_from_slice(&[4, 1]);
        out.extend_from_slice(b"USED");
        out.extend_from_slice(&9u16.to_le_bytes());
        out.extend_from_slice(&[4, 0]);
        out.extend_from_slice(&4e9f32.to_le_bytes());
        out.push(0);
        out.extend_from_slice(&bytes[used + 3..]);
        match read_c3d(&out) {
            Err(e @ C3dError::BadParameter { .. }) => assert!(e.to_string().contains("POINT:USED"), "{e}"),
            r => panic!("{:?}", r.map(|f| f.point_labels.len())),
        }
    }

    /// A reference C3D file, or `None` (skip) when the reference folder is absent.
    fn reference(name: &str) -> Option<Vec<u8>> {
        let dir: PathBuf = crate::formats::require_reference_data()?.join("c3d");
        Some(std::fs::read(dir.join(name)).unwrap_or_else(|e| panic!("{}: {e}", dir.join(name).display())))
    }

    fn check_sample01(file: &C3dFile, relative_tol: f32) {
        assert_eq!(file.point_labels.len(), 26);
        assert_eq!(file.point_labels[..4], ["RFT1", "RFT2", "RFT3", "LFT1"]);
        assert_eq!(file.frames.len(), 450);
        assert!(file.frames.iter().all(|f| f.len() == 26));
        assert_eq!(file.first_frame, 1);
        assert!((file.point_rate_hz - 50.0).abs() < 1e-6);
        assert_eq!(file.analog_labels.len(), 16);
        assert_eq!(file.analog_labels[..4], ["FX1", "FY1", "FZ1", "MX1"]);
        assert!((file.analog_rate_hz - 200.0).abs() < 1e-6);
        assert_eq!(file.analog.len(), 450);
        assert!(file.analog.iter().all(|a| a.len() == 4 * 16));
        assert_eq!(file.point_units, "mm");
        assert_eq!(file.processor, Processor::Intel);
        let p = file.frames[0][0].expect("RFT1 is valid in frame 1");
        for (got, want) in p.xyz.iter().zip([248.58334f32, 226.83334, 37.416668]) {
            assert!((got - want).abs() <= relative_tol * want.abs().max(1.0), "RFT1 {:?}", p.xyz);
        }
        assert!((p.residual - 1.333_333_4).abs() < 1e-6, "residual {}", p.residual);
        assert_eq!(p.camera_mask, 62);
    }

    #[test]
    fn formats_c3d_reads_sample01_float_and_integer() {
        let (Some(pr), Some(pi)) = (reference("sample01_Eb015pr.c3d"), reference("sample01_Eb015pi.c3d")) else {
            return;
        };
        let pr = read_c3d(&pr).unwrap();
        let pi = read_c3d(&pi).unwrap();
        check_sample01(&pr, 1e-4 / 248.0);
        check_sample01(&pi, 6e-5);
        // Same trial in two encodings: same validity, masks, residuals; xyz to int16 x scale precision.
        for (f, (a, b)) in pr.frames.iter().zip(&pi.frames).enumerate() {
            for (p, (a, b)) in a.iter().zip(b).enumerate() {
                match (a, b) {
                    (None, None) => {}
                    (Some(a), Some(b)) => {
                        assert_eq!(a.camera_mask, b.camera_mask, "frame {f} point {p}");
                        assert!((a.residual - b.residual).abs() < 1e-5);
                        for k in 0..3 {
                            assert!((a.xyz[k] - b.xyz[k]).abs() <= 6e-5 * a.xyz[k].abs().max(1.0), "{f} {p}");
                        }
                    }
                    _ => panic!("frame {f} point {p}: validity differs: {a:?} vs {b:?}"),
                }
            }
        }
        for (a, b) in pr.analog.iter().flatten().zip(pi.analog.iter().flatten()) {
            assert!((a - b).abs() <= 1e-4 * a.abs().max(1.0), "analog {a} vs {b}");
        }
        assert!(pr.frames.iter().flatten().any(Option::is_none), "the sample has invalid points");
    }

    #[test]
    #[allow(clippy::float_cmp)] // exact decodes of exactly representable numbers are the point
    fn formats_c3d_codecs_decode_known_numbers() {
        // VAX F-floating 1.0: exponent 129, fraction 0: words 0x4080, 0x0000, each little-endian.
        assert_eq!(Codec(Processor::Dec).f32([0x80, 0x40, 0x00, 0x00]), 1.0);
        // -2.5 = -0.101b x 2^2: sign 1, exponent 130, top fraction bits 01: word 0xC120.
        assert_eq!(Codec(Processor::Dec).f32([0x20, 0xC1, 0x00, 0x00]), -2.5);
        // A fraction in the low word: 1 + 2^-23 (the smallest step above 1).
        assert_eq!(Codec(Processor::Dec).f32([0x80, 0x40, 0x01, 0x00]), 1.0 + f32::EPSILON);
        // Exponent 0: zero, or the reserved operand with the sign set.
        assert_eq!(Codec(Processor::Dec).f32([0x00, 0x00, 0x12, 0x34]), 0.0);
        assert!(Codec(Processor::Dec).f32([0x00, 0x80, 0x00, 0x00]).is_nan());
        assert_eq!(Codec(Processor::Mips).f32(1.5f32.to_be_bytes()), 1.5);
        assert_eq!(Codec(Processor::Mips).u16([0x12, 0x34]), 0x1234);
        assert_eq!(Codec(Processor::Dec).u16([0x12, 0x34]), 0x3412);
        assert_eq!(Codec(Processor::Intel).i16([0xFF, 0xFF]), -1);
    }

    #[test]
    #[allow(clippy::float_cmp)] // the twins must agree bit for bit
    fn formats_c3d_reads_dec_and_mips_samples_as_their_intel_twins() {
        // sample01 is one trial written by three processor types, in float (r) and integer (i):
        // Eb015p* Intel, Eb015v* DEC (VAX), Eb015s* SGI/MIPS. Every number must agree with the Intel
        // twin's: integers exactly; floats exactly too, since VAX F and IEEE single carry the same 24-bit
        // significand and these values are far from either format's range limits.
        for (intel, others) in [
            ("sample01_Eb015pr.c3d", ["sample01_Eb015vr.c3d", "sample01_Eb015sr.c3d"]),
            ("sample01_Eb015pi.c3d", ["sample01_Eb015vi.c3d", "sample01_Eb015si.c3d"]),
        ] {
            let Some(bytes) = reference(intel) else { return };
            let want = read_c3d(&bytes).unwrap();
            for (name, processor) in others.iter().zip([Processor::Dec, Processor::Mips]) {
                let got = read_c3d(&reference(name).unwrap()).unwrap_or_else(|e| panic!("{name}: {e}"));
                assert_eq!(got.processor, processor, "{name}");
                assert_eq!(got.point_labels, want.point_labels, "{name}");
                assert_eq!(got.analog_labels, want.analog_labels, "{name}");
                assert_eq!(got.point_rate_hz, want.point_rate_hz, "{name}");
                assert_eq!(got.analog_rate_hz, want.analog_rate_hz, "{name}");
                assert_eq!(got.first_frame, want.first_frame, "{name}");
                assert_eq!(got.frames, want.frames, "{name}: points");
                assert_eq!(got.analog, want.analog, "{name}: analog");
            }
        }
    }

    #[test]
    fn formats_c3d_round_trip_keeps_every_parameter_group_of_the_reference_files() {
        let names = crate::formats::reference_paths("c3d", "c3d");
        if names.is_empty() {
            return;
        }
        let mut checked = 0;
        for path in &names {
            let Ok(file) = read_c3d(&std::fs::read(path).unwrap()) else { continue };
            let name = path.file_name().unwrap().to_string_lossy().to_string();
            let mut bytes = Vec::new();
            if let Err(e) = write_c3d(&mut bytes, &file) {
                // Content our writer cannot hold must be refused by name, not lost silently.
                println!("{name}: not rewritten: {e}");
                continue;
            }
            let back = read_c3d(&bytes).unwrap_or_else(|e| panic!("{name}: rewrite unreadable: {e}"));
            // Every group and parameter the writer does not manage, exactly (names, descriptions,
            // dimensions, values), in file order.
            // Group order is not kept (the writer's own four come first); parameter order within a
            // group is.
            let sorted = |f: &C3dFile| {
                let mut g = f.groups.clone();
                g.sort_by_key(|g| g.name.to_ascii_uppercase());
                g
            };
            let (back_groups, file_groups) = (sorted(&back), sorted(&file));
            let names = |groups: &[C3dGroup]| -> Vec<String> {
                groups.iter().flat_map(|g| g.parameters.iter().map(move |p| format!("{}:{}", g.name, p.name))).collect()
            };
            assert_eq!(names(&back_groups), names(&file_groups), "{name}: parameter names");
            for (a, b) in back_groups.iter().zip(&file_groups) {
                assert_eq!((&a.name, &a.description), (&b.name, &b.description), "{name}");
                for (pa, pb) in a.parameters.iter().zip(&b.parameters) {
                    assert_eq!(pa, pb, "{name}: {}:{}", a.name, pa.name);
                }
            }
            assert_eq!(back.point_labels, file.point_labels, "{name}");
            assert_eq!(back.frames.len(), file.frames.len(), "{name}");
            assert_eq!(back.events, file.events, "{name}: events travel in the EVENT group");
            let kept: usize = file.groups.iter().map(|g| g.parameters.len()).sum();
            println!("{name}: {} groups, {kept} parameters kept", file.groups.len());
            checked += 1;
        }
        assert!(checked >= 20, "only {checked} reference files rewritten");
    }

    #[test]
    fn formats_c3d_reads_every_reference_file_without_panicking() {
        let names = crate::formats::reference_paths("c3d", "c3d");
        if names.is_empty() {
            return;
        }
        assert!(names.len() >= 20, "{} C3D files", names.len());
        let mut read = 0;
        for path in &names {
            let bytes = std::fs::read(path).unwrap();
            match read_c3d(&bytes) {
                Ok(f) => {
                    read += 1;
                    eprintln!(
                        "{}: {} points, {} frames at {} Hz, {} analog at {} Hz",
                        path.display(),
                        f.point_labels.len(),
                        f.frames.len(),
                        f.point_rate_hz,
                        f.analog_labels.len(),
                        f.analog_rate_hz
                    );
                }
                Err(e) => eprintln!("{}: {e}", path.display()),
            }
        }
        assert!(read >= 15, "only {read} of {} reference files read", names.len());
    }

    /// Mutates copies of `base` (random bytes, interesting values, truncation) and reads them.
    fn fuzz(base: &[u8], rng: &mut XorShift, rounds: usize, hot_len: usize) {
        for _ in 0..rounds {
            let mut bytes = base.to_vec();
            for _ in 0..1 + rng.below(8) {
                // Mostly the header and parameters, where the structure is.
                let at = if rng.below(4) == 0 { rng.below(bytes.len()) } else { rng.below(hot_len.min(bytes.len())) };
                bytes[at] = match rng.below(4) {
                    0 => 0,
                    1 => 0xFF,
                    2 => [0x7F, 0x80, 0x01, 0xFE][rng.below(4)],
                    _ => rng.next() as u8,
                };
            }
            if rng.below(3) == 0 {
                bytes.truncate(rng.below(bytes.len() + 1));
            }
            if let Ok(file) = read_c3d(&bytes) {
                rewrite_reads_back(&file);
            }
        }
    }

    /// Whatever the reader gives and the writer accepts must read back with the same points.
    fn rewrite_reads_back(file: &C3dFile) {
        let mut out = Vec::new();
        if write_c3d(&mut out, file).is_err() {
            return;
        }
        let back = read_c3d(&out).unwrap();
        assert_eq!(back.point_labels, file.point_labels);
        assert_eq!(back.frames.len(), file.frames.len());
        for (a, b) in file.frames.iter().zip(&back.frames) {
            for (a, b) in a.iter().zip(b) {
                assert_eq!(
                    a.map(|p| (p.xyz.map(f32::to_bits), p.camera_mask)),
                    b.map(|p| (p.xyz.map(f32::to_bits), p.camera_mask))
                );
            }
        }
    }

    #[test]
    fn formats_c3d_fuzz_reader_never_panics() {
        let mut rng = XorShift(0x00C3_D00F_u64);
        let written = write(&synthetic(6, 25, 7));
        fuzz(&written, &mut rng, 3000, 3 * BLOCK);
        for len in 0..written.len().min(4 * BLOCK) {
            let _ = read_c3d(&written[..len]);
        }
        if let Some(real) = reference("sample01_Eb015pr.c3d") {
            fuzz(&real, &mut rng, 3000, 11 * BLOCK);
        }
        if let Some(real) = reference("sample01_Eb015pi.c3d") {
            fuzz(&real, &mut rng, 1000, 11 * BLOCK);
        }
    }

    /// Header events, against the files' own header bytes as ezc3d 1.7.2 reports them: the Eb015 set
    /// (Intel, DEC and MIPS twins of one trial) has RIC 2.72 s, RHS 5.40 s, RTO 7.32 s; the MIPS twin
    /// must read the same through its big-endian words.
    #[test]
    fn formats_c3d_reads_header_events() {
        let Some(dir) = crate::formats::require_reference_data() else { return };
        for name in ["sample01_Eb015pi.c3d", "sample01_Eb015vi.c3d", "sample01_Eb015si.c3d"] {
            let f = read_c3d(&std::fs::read(dir.join("c3d").join(name)).unwrap()).unwrap();
            let got: Vec<(&str, f32, bool)> =
                f.header_events.iter().map(|e| (e.label.as_str(), e.time_s, e.displayed)).collect();
            assert_eq!(got.len(), 3, "{name}: {got:?}");
            for ((label, time, _), (want_label, want_time)) in
                got.iter().zip([("RIC", 2.72f32), ("RHS", 5.4), ("RTO", 7.32)])
            {
                assert_eq!(*label, want_label, "{name}");
                // f32 as stored; DEC's F-floating converts exactly to IEEE for these values.
                assert!((time - want_time).abs() < 1e-6, "{name}: {label} at {time}");
            }
        }
        let none = read_c3d(&std::fs::read(dir.join("c3d/sample03_gait-pig.c3d")).unwrap()).unwrap();
        assert!(none.header_events.is_empty());
    }

    /// Header events and the EVENT group written from `events` come back as written; `set_events`
    /// on a file read replaces the events the file had (the Vicon gait file's 18).
    #[test]
    #[allow(clippy::float_cmp)] // header times are f32 written and read bit for bit
    fn formats_c3d_writes_events() {
        let mut file = synthetic(4, 10, 3);
        file.header_events = vec![
            C3dHeaderEvent { label: "RHS".into(), time_s: 0.125, displayed: true },
            C3dHeaderEvent { label: "LTO".into(), time_s: 0.5, displayed: false },
        ];
        file.events = vec![
            C3dEvent { label: "Foot Strike".into(), context: "Right".into(), time_s: 61.25 },
            C3dEvent { label: "Foot Off".into(), context: "Left".into(), time_s: 0.375 },
        ];
        let mut bytes = Vec::new();
        write_c3d(&mut bytes, &file).unwrap();
        let back = read_c3d(&bytes).unwrap();
        assert_eq!(back.header_events, file.header_events);
        assert_eq!(back.events.len(), 2);
        for (a, b) in back.events.iter().zip(&file.events) {
            assert_eq!((&a.label, &a.context), (&b.label, &b.context));
            // minutes + seconds in f32: 61.25 = 1 min 1.25 s, exact in binary.
            assert_eq!(a.time_s, b.time_s);
        }
        // A second round trip keeps them (now carried by the EVENT group the reader kept).
        let mut again = Vec::new();
        write_c3d(&mut again, &back).unwrap();
        assert_eq!(read_c3d(&again).unwrap().events, back.events);

        let mut too_many = file.clone();
        too_many.header_events = vec![C3dHeaderEvent { label: "X".into(), time_s: 0.0, displayed: true }; 19];
        assert!(write_c3d(Vec::new(), &too_many).is_err());
        too_many.header_events = vec![C3dHeaderEvent { label: "TOOLONG".into(), time_s: 0.0, displayed: true }];
        assert!(write_c3d(Vec::new(), &too_many).is_err());

        let Some(dir) = crate::formats::require_reference_data() else { return };
        let mut vicon =
            read_c3d(&std::fs::read(dir.join("c3d/sample00_Vicon_pyCGM2_CGM24_Walking01.c3d")).unwrap()).unwrap();
        assert_eq!(vicon.events.len(), 18);
        vicon.set_events(vec![C3dEvent { label: "Start".into(), context: "General".into(), time_s: 1.5 }]);
        let mut bytes = Vec::new();
        write_c3d(&mut bytes, &vicon).unwrap();
        let back = read_c3d(&bytes).unwrap();
        assert_eq!(back.events, vicon.events);
        assert_eq!(back.point_labels, vicon.point_labels);
    }

    /// `EVENT` parameters, against ezc3d 1.7.2's reading of the same files: the Vicon gait file has 18
    /// events, the first "Foot Strike" in context "Left" at 0 min 2.7320001 s (float32); the Motion
    /// Analysis jump keeps its names in CONTEXTS with empty LABELS ("Start" at 0.0166667 s).
    #[test]
    fn formats_c3d_reads_parameter_events() {
        let Some(dir) = crate::formats::require_reference_data() else { return };
        let f = read_c3d(&std::fs::read(dir.join("c3d/sample00_Vicon_pyCGM2_CGM24_Walking01.c3d")).unwrap()).unwrap();
        assert_eq!(f.events.len(), 18);
        assert_eq!((f.events[0].label.as_str(), f.events[0].context.as_str()), ("Foot Strike", "Left"));
        assert!((f.events[0].time_s - 2.732_000_112_533_569_3).abs() < 1e-12, "{:?}", f.events[0]);
        assert_eq!((f.events[2].label.as_str(), f.events[2].context.as_str()), ("Foot Strike", "Right"));
        let j = read_c3d(&std::fs::read(dir.join("c3d/sample00_MotionAnalysis_Sample_Jump2.c3d")).unwrap()).unwrap();
        assert_eq!(j.events.len(), 4);
        assert_eq!((j.events[0].label.as_str(), j.events[0].context.as_str()), ("", "Start"));
        assert!((j.events[0].time_s - 0.016_666_667_535_901_07).abs() < 1e-12);
        let none = read_c3d(&std::fs::read(dir.join("c3d/sample01_Eb015pi.c3d")).unwrap()).unwrap();
        assert!(none.events.is_empty());
    }
}
