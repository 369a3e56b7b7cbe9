//! Acclaim ASF (skeleton) and AMC (motion) files, as used by the CMU motion-capture database.
//!
//! Follows the Acclaim format as documented by the University of Wisconsin graphics group
//! ("ASF/AMC", research.cs.wisc.edu, cs-838-1999) and the CMU mocap FAQ.
//!
//! # ASF
//!
//! Sections (each introduced by a line starting with `:`): `:version`, `:name`, `:units`
//! (`mass`, `length`, `angle deg|rad`), `:documentation` (free text until the next section),
//! `:root` (`order`, `axis`, `position`, `orientation`), `:bonedata` (`begin` ... `end` blocks with
//! `id`, `name`, `direction`, `length`, `axis x y z ORDER`, `dof`, `limits`) and `:hierarchy`
//! (`begin`, lines `parent child child ...`, `end`). `#` starts a comment anywhere on a line.
//! Unknown sections and unknown keywords inside `:units`, `:root` and bone blocks are errors.
//! Every bone must be attached by the hierarchy (to `root` or another bone), exactly once.
//!
//! ## Units
//!
//! `length` is the Acclaim global length multiplier: lengths in the file (bone lengths, root
//! position, AMC root translations) are *inches multiplied by `length`*, so
//! `inches = value / length`. This is the CMU convention (their FAQ: metres =
//! value * (1 / 0.45) * 0.0254 for `length 0.45`); see [`Asf::metres_per_unit`]. This module never
//! rescales: everything, including [`bone_world_positions`], stays in file units. `angle` gives the
//! unit of the ASF's `axis`, `orientation` and `limits`; AMC angles use the AMC's own
//! `:DEGREES`/`:RADIANS` flag.
//!
//! # AMC
//!
//! Optional `:FULLY-SPECIFIED` and `:DEGREES`/`:RADIANS` keywords (before the first frame), then
//! frames: a line with the frame number alone, then `bonename v1 v2 ...` lines in any order. Values
//! follow the bone's `dof` order (the root's follow `:root order`).
//!
//! # Forward kinematics
//!
//! See [`bone_world_positions`]. Vectors are columns here; the Acclaim documentation writes the
//! same with row vectors as `v * C^-1 * M * C * (parent)`.
//!
//! All readers work on `&str`, report errors with 1-based line numbers and never panic.
//! Numbers are written with Rust's shortest round-trip formatting, so write then read is exact.

use std::collections::{HashMap, VecDeque};
use std::io::Write;

use nalgebra::{Matrix3, Rotation3, Vector3};

/// Errors from reading or writing ASF/AMC files.
#[derive(Debug, thiserror::Error)]
pub enum AsfError {
    /// Malformed text at a given 1-based line.
    #[error("line {line}: {message}")]
    Parse {
        /// 1-based line number (the last line + 1 for "unexpected end of input").
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// An AMC that does not fit an ASF (see [`validate_amc`]).
    #[error("AMC does not match the skeleton: {0}")]
    Mismatch(String),
    /// Content that cannot be written (e.g. a name with whitespace).
    #[error("cannot write ASF/AMC: {0}")]
    InvalidInput(String),
    /// Writing failed.
    #[error("I/O error while writing ASF/AMC: {0}")]
    Io(#[from] std::io::Error),
}

/// One degree of freedom of the root or a bone.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Dof {
    /// Translation along x.
    Tx,
    /// Translation along y.
    Ty,
    /// Translation along z.
    Tz,
    /// Rotation about x.
    Rx,
    /// Rotation about y.
    Ry,
    /// Rotation about z.
    Rz,
    /// Change of bone length (`l`), added to the bone's length.
    L,
}

impl Dof {
    /// Parses `tx`..`rz`, `l` (any case).
    pub fn parse(token: &str) -> Option<Dof> {
        Some(match token.to_ascii_lowercase().as_str() {
            "tx" => Dof::Tx,
            "ty" => Dof::Ty,
            "tz" => Dof::Tz,
            "rx" => Dof::Rx,
            "ry" => Dof::Ry,
            "rz" => Dof::Rz,
            "l" => Dof::L,
            _ => return None,
        })
    }

    /// Lower-case name as used in bone `dof` lines (`rx`, `l`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Dof::Tx => "tx",
            Dof::Ty => "ty",
            Dof::Tz => "tz",
            Dof::Rx => "rx",
            Dof::Ry => "ry",
            Dof::Rz => "rz",
            Dof::L => "l",
        }
    }
}

/// The `:units` section.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AsfUnits {
    /// Mass multiplier.
    pub mass: f64,
    /// Length multiplier: file lengths are inches times this (CMU: 0.45).
    pub length: f64,
    /// `true` for `angle deg`, `false` for `angle rad`.
    pub angle_deg: bool,
}

impl Default for AsfUnits {
    fn default() -> Self {
        AsfUnits { mass: 1.0, length: 1.0, angle_deg: true }
    }
}

/// The `:root` section.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AsfRoot {
    /// Order of the root's values in each AMC frame (e.g. TX TY TZ RX RY RZ).
    pub order: Vec<Dof>,
    /// Order of the rotation axes of `orientation`, a permutation of "XYZ".
    pub axis: String,
    /// Rest position, used for translation components without a dof.
    pub position: [f64; 3],
    /// Rest orientation (Euler angles in `axis` order, ASF angle unit).
    pub orientation: [f64; 3],
}

impl Default for AsfRoot {
    fn default() -> Self {
        AsfRoot { order: Vec::new(), axis: "XYZ".to_string(), position: [0.0; 3], orientation: [0.0; 3] }
    }
}

/// One `begin` ... `end` block of `:bonedata`, with its parent from `:hierarchy`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AsfBone {
    /// `id` (defaults to the 1-based position in the file when absent).
    pub id: u32,
    /// Bone name (unique, not "root").
    pub name: String,
    /// Unit direction of the bone in the global rest pose.
    pub direction: [f64; 3],
    /// Bone length, in file length units.
    pub length: f64,
    /// Euler angles of the bone's local axes in the global rest pose (ASF angle unit).
    pub axis: [f64; 3],
    /// Order of `axis`, a permutation of "XYZ" (first letter applied first).
    pub axis_order: String,
    /// Degrees of freedom, in the order of the AMC values.
    pub dofs: Vec<Dof>,
    /// Limits, one `(min, max)` per dof (or empty); may be infinite.
    pub limits: Vec<(f64, f64)>,
    /// Index of the parent in [`Asf::bones`]; `None` = the root.
    pub parent: Option<usize>,
}

/// A parsed ASF skeleton.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Asf {
    /// `:version` text (e.g. "1.10").
    pub version: String,
    /// `:name` text.
    pub name: String,
    /// `:units`.
    pub units: AsfUnits,
    /// `:documentation` lines (trimmed, non-empty, comments removed).
    pub documentation: Vec<String>,
    /// `:root`.
    pub root: AsfRoot,
    /// Bones in file order.
    pub bones: Vec<AsfBone>,
}

impl Asf {
    /// Index of the bone called `name`.
    pub fn bone_index(&self, name: &str) -> Option<usize> {
        self.bones.iter().position(|b| b.name == name)
    }

    /// Metres per file length unit under the CMU convention: `0.0254 / units.length`.
    pub fn metres_per_unit(&self) -> f64 {
        0.0254 / self.units.length
    }
}

/// One AMC frame.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct AmcFrame {
    /// Frame number as written in the file.
    pub number: u32,
    /// `(bone name, values)` in file order; the root is called "root".
    pub values: Vec<(String, Vec<f64>)>,
}

impl AmcFrame {
    /// The values of the bone (or "root") called `name`, if present.
    pub fn get(&self, name: &str) -> Option<&[f64]> {
        self.values.iter().find(|(n, _)| n == name).map(|(_, v)| v.as_slice())
    }
}

/// A parsed AMC motion.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Amc {
    /// Whether the file declared `:FULLY-SPECIFIED`.
    pub fully_specified: bool,
    /// `true` for `:DEGREES` (also the default), `false` for `:RADIANS`.
    pub degrees: bool,
    /// Frames in file order.
    pub frames: Vec<AmcFrame>,
}

impl Default for Amc {
    fn default() -> Self {
        Amc { fully_specified: true, degrees: true, frames: Vec::new() }
    }
}

impl Amc {
    /// [`bone_world_positions_with`] for every frame, using this file's angle unit.
    pub fn world_positions(&self, asf: &Asf) -> Vec<Vec<[f64; 3]>> {
        self.frames.iter().map(|f| bone_world_positions_with(asf, f, self.degrees)).collect()
    }
}

fn perr(line: usize, message: impl Into<String>) -> AsfError {
    AsfError::Parse { line, message: message.into() }
}

/// Lines with comments removed and whitespace trimmed, numbered from 1; empty ones dropped.
fn clean_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines().enumerate().filter_map(|(i, l)| {
        let l = l.split('#').next().unwrap_or("").trim();
        (!l.is_empty()).then_some((i + 1, l))
    })
}

fn number(token: &str, line: usize, what: &str) -> Result<f64, AsfError> {
    match token.parse::<f64>() {
        Ok(v) if !v.is_nan() => Ok(v),
        _ => Err(perr(line, format!("bad number {token:?} for {what}"))),
    }
}

fn numbers<const N: usize>(tokens: &[&str], line: usize, what: &str) -> Result<[f64; N], AsfError> {
    if tokens.len() != N {
        return Err(perr(line, format!("{what} needs {N} numbers, found {}", tokens.len())));
    }
    let mut out = [0.0; N];
    for (o, t) in out.iter_mut().zip(tokens) {
        *o = number(t, line, what)?;
    }
    Ok(out)
}

fn axis_order(token: &str, line: usize) -> Result<String, AsfError> {
    let up = token.to_ascii_uppercase();
    let mut chars: Vec<char> = up.chars().collect();
    chars.sort_unstable();
    if chars != ['X', 'Y', 'Z'] {
        return Err(perr(line, format!("bad axis order {token:?}: expected a permutation of XYZ")));
    }
    Ok(up)
}

fn dofs(tokens: &[&str], line: usize) -> Result<Vec<Dof>, AsfError> {
    tokens.iter().map(|t| Dof::parse(t).ok_or_else(|| perr(line, format!("unknown dof {t:?}")))).collect()
}

/// Parses `(a b) (c d)` pairs.
fn limit_pairs(text: &str, line: usize, out: &mut Vec<(f64, f64)>) -> Result<(), AsfError> {
    let spaced = text.replace('(', " ( ").replace(')', " ) ");
    let tokens: Vec<&str> = spaced.split_whitespace().collect();
    let mut chunks = tokens.chunks(4);
    for c in &mut chunks {
        match c {
            ["(", a, b, ")"] => out.push((number(a, line, "limit")?, number(b, line, "limit")?)),
            _ => return Err(perr(line, format!("bad limits {text:?}: expected (min max) pairs"))),
        }
    }
    Ok(())
}

fn split_key(l: &str) -> (&str, &str) {
    match l.find(char::is_whitespace) {
        Some(i) => (&l[..i], l[i..].trim()),
        None => (l, ""),
    }
}

#[derive(Clone, Copy, PartialEq)]
enum Section {
    None,
    Units,
    Documentation,
    Root,
    BoneData,
    Hierarchy,
}

/// Reads an ASF skeleton.
pub fn read_asf(text: &str) -> Result<Asf, AsfError> {
    let mut asf = Asf::default();
    let mut section = Section::None;
    // Bone being read: (bone, line of `begin`, whether the last key was `limits`, line of `name`).
    let mut bone: Option<(AsfBone, usize, bool)> = None;
    let mut bone_lines: Vec<usize> = Vec::new();
    let mut index: HashMap<String, usize> = HashMap::new();
    let mut hierarchy_open: Option<usize> = None;
    let mut hierarchy_seen = false;
    let mut links: Vec<(usize, Vec<String>)> = Vec::new();
    let mut last_line = 0;
    for (n, l) in clean_lines(text) {
        last_line = n;
        if l.starts_with(':') {
            if let Some((_, begin, _)) = &bone {
                return Err(perr(n, format!("new section inside the bone block begun at line {begin}")));
            }
            if let Some(begin) = hierarchy_open {
                return Err(perr(n, format!("new section inside the hierarchy block begun at line {begin}")));
            }
            let (key, rest) = split_key(l);
            section = match key.to_ascii_lowercase().as_str() {
                ":version" => {
                    asf.version = rest.to_string();
                    Section::None
                }
                ":name" => {
                    asf.name = rest.to_string();
                    Section::None
                }
                ":units" => Section::Units,
                ":documentation" => Section::Documentation,
                ":root" => Section::Root,
                ":bonedata" => Section::BoneData,
                ":hierarchy" => {
                    if hierarchy_seen {
                        return Err(perr(n, "second :hierarchy section"));
                    }
                    hierarchy_seen = true;
                    Section::Hierarchy
                }
                _ => return Err(perr(n, format!("unknown section {key:?}"))),
            };
            if !rest.is_empty() && !matches!(key.to_ascii_lowercase().as_str(), ":version" | ":name") {
                return Err(perr(n, format!("unexpected text after {key}")));
            }
            continue;
        }
        let (key, rest) = split_key(l);
        let tokens: Vec<&str> = rest.split_whitespace().collect();
        match section {
            Section::None => return Err(perr(n, format!("text outside any section: {l:?}"))),
            Section::Documentation => asf.documentation.push(l.to_string()),
            Section::Units => match key {
                "mass" => asf.units.mass = numbers::<1>(&tokens, n, "mass")?[0],
                "length" => asf.units.length = numbers::<1>(&tokens, n, "length")?[0],
                "angle" => {
                    asf.units.angle_deg = match tokens.as_slice() {
                        [t] if t.eq_ignore_ascii_case("deg") => true,
                        [t] if t.eq_ignore_ascii_case("rad") => false,
                        _ => return Err(perr(n, format!("bad angle unit {rest:?}: expected deg or rad"))),
                    }
                }
                _ => return Err(perr(n, format!("unknown unit {key:?}"))),
            },
            Section::Root => match key {
                "order" => asf.root.order = dofs(&tokens, n)?,
                "axis" => match tokens.as_slice() {
                    [t] => asf.root.axis = axis_order(t, n)?,
                    _ => return Err(perr(n, "root axis needs one axis order such as XYZ")),
                },
                "position" => asf.root.position = numbers::<3>(&tokens, n, "position")?,
                "orientation" => asf.root.orientation = numbers::<3>(&tokens, n, "orientation")?,
                _ => return Err(perr(n, format!("unknown root keyword {key:?}"))),
            },
            Section::BoneData => {
                let Some((b, begin, in_limits)) = bone.as_mut() else {
                    if l == "begin" {
                        let id = asf.bones.len() as u32 + 1;
                        bone = Some((
                            AsfBone {
                                id,
                                name: String::new(),
                                direction: [0.0; 3],
                                length: 0.0,
                                axis: [0.0; 3],
                                axis_order: "XYZ".to_string(),
                                dofs: Vec::new(),
                                limits: Vec::new(),
                                parent: None,
                            },
                            n,
                            false,
                        ));
                        continue;
                    }
                    return Err(perr(n, format!("expected begin in :bonedata, found {l:?}")));
                };
                if l.starts_with('(') {
                    if !*in_limits {
                        return Err(perr(n, "limit pair outside a limits entry"));
                    }
                    limit_pairs(l, n, &mut b.limits)?;
                    continue;
                }
                *in_limits = false;
                match key {
                    "end" if rest.is_empty() => {
                        if b.name.is_empty() {
                            return Err(perr(n, format!("bone block begun at line {begin} has no name")));
                        }
                        if !b.limits.is_empty() && b.limits.len() != b.dofs.len() {
                            return Err(perr(
                                n,
                                format!("bone {} has {} dofs but {} limits", b.name, b.dofs.len(), b.limits.len()),
                            ));
                        }
                        if index.contains_key(&b.name) {
                            return Err(perr(n, format!("duplicate bone name {:?}", b.name)));
                        }
                        let begin = *begin;
                        if let Some((b, _, _)) = bone.take() {
                            index.insert(b.name.clone(), asf.bones.len());
                            asf.bones.push(b);
                            bone_lines.push(begin);
                        }
                    }
                    "id" => {
                        b.id = match tokens.as_slice() {
                            [t] => t.parse().map_err(|_| perr(n, format!("bad bone id {t:?}")))?,
                            _ => return Err(perr(n, "id needs one integer")),
                        }
                    }
                    "name" => match tokens.as_slice() {
                        [t] if !t.eq_ignore_ascii_case("root") => b.name = t.to_string(),
                        [_] => return Err(perr(n, "a bone may not be called root")),
                        _ => return Err(perr(n, "name needs one word")),
                    },
                    "direction" => b.direction = numbers::<3>(&tokens, n, "direction")?,
                    "length" => b.length = numbers::<1>(&tokens, n, "length")?[0],
                    "axis" => match tokens.as_slice() {
                        [x, y, z, order] => {
                            b.axis = numbers::<3>(&[x, y, z], n, "axis")?;
                            b.axis_order = axis_order(order, n)?;
                        }
                        _ => return Err(perr(n, "axis needs three angles and an order such as XYZ")),
                    },
                    "dof" => b.dofs = dofs(&tokens, n)?,
                    "limits" => {
                        b.limits.clear();
                        limit_pairs(rest, n, &mut b.limits)?;
                        *in_limits = true;
                    }
                    _ => return Err(perr(n, format!("unknown bone keyword {key:?}"))),
                }
            }
            Section::Hierarchy => {
                if hierarchy_open.is_none() {
                    if l == "begin" {
                        hierarchy_open = Some(n);
                        continue;
                    }
                    return Err(perr(n, format!("expected begin in :hierarchy, found {l:?}")));
                }
                if l == "end" {
                    hierarchy_open = None;
                    section = Section::None;
                    continue;
                }
                links.push((n, l.split_whitespace().map(str::to_string).collect()));
            }
        }
    }
    let eof = last_line + 1;
    if let Some((_, begin, _)) = bone {
        return Err(perr(eof, format!("unexpected end of input inside the bone block begun at line {begin}")));
    }
    if let Some(begin) = hierarchy_open {
        return Err(perr(eof, format!("unexpected end of input inside the hierarchy begun at line {begin}")));
    }
    let mut attached = vec![false; asf.bones.len()];
    for (n, names) in &links {
        let Some((parent, children)) = names.split_first() else { continue };
        let parent = if parent == "root" {
            None
        } else {
            Some(index.get(parent).copied().ok_or_else(|| perr(*n, format!("unknown bone {parent:?} in hierarchy")))?)
        };
        for child in children {
            let c =
                index.get(child).copied().ok_or_else(|| perr(*n, format!("unknown bone {child:?} in hierarchy")))?;
            if attached[c] {
                return Err(perr(*n, format!("bone {child:?} has two parents in hierarchy")));
            }
            attached[c] = true;
            asf.bones[c].parent = parent;
        }
    }
    if let Some(i) = attached.iter().position(|a| !a) {
        return Err(perr(bone_lines[i], format!("bone {:?} is missing from the hierarchy", asf.bones[i].name)));
    }
    let reached = topological_order(&asf).len();
    if reached != asf.bones.len() {
        let mut seen = vec![false; asf.bones.len()];
        for i in topological_order(&asf) {
            seen[i] = true;
        }
        let i = seen.iter().position(|s| !s).unwrap_or(0);
        let line = bone_lines.get(i).copied().unwrap_or(0);
        let name = asf.bones.get(i).map_or("", |b| b.name.as_str());
        return Err(perr(line, format!("bone {name:?} is in a hierarchy cycle")));
    }
    Ok(asf)
}

/// Bone indices reachable from the root, parents before children (breadth first).
fn topological_order(asf: &Asf) -> Vec<usize> {
    let n = asf.bones.len();
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); n + 1];
    for (i, b) in asf.bones.iter().enumerate() {
        match b.parent {
            None => children[n].push(i),
            Some(p) if p < n => children[p].push(i),
            Some(_) => {}
        }
    }
    let mut order = Vec::with_capacity(n);
    let mut seen = vec![false; n];
    let mut queue: VecDeque<usize> = children[n].iter().copied().collect();
    while let Some(i) = queue.pop_front() {
        if std::mem::replace(&mut seen[i], true) {
            continue;
        }
        order.push(i);
        queue.extend(children[i].iter().copied());
    }
    order
}

fn check_word(what: &str, s: &str) -> Result<(), AsfError> {
    if s.is_empty() || s.chars().any(|c| c.is_whitespace() || c == '#' || c.is_control()) || s.starts_with(':') {
        return Err(AsfError::InvalidInput(format!("{what} {s:?} must be one word without '#' or a leading ':'")));
    }
    Ok(())
}

fn check_text(what: &str, s: &str) -> Result<(), AsfError> {
    if s.contains('#') || s.contains('\n') || s.contains('\r') || s.trim() != s {
        return Err(AsfError::InvalidInput(format!("{what} {s:?} must be one trimmed line without '#'")));
    }
    Ok(())
}

/// Writes an ASF. Reading the output back gives an equal [`Asf`].
pub fn write_asf<W: Write>(mut out: W, asf: &Asf) -> Result<(), AsfError> {
    check_text("version", &asf.version)?;
    check_text("name", &asf.name)?;
    let mut s = String::new();
    s.push_str("# ASF written by mocapd\n");
    s.push_str(&format!(":version {}\n:name {}\n", asf.version, asf.name).replace(" \n", "\n"));
    s.push_str(&format!(
        ":units\n  mass {}\n  length {}\n  angle {}\n",
        asf.units.mass,
        asf.units.length,
        if asf.units.angle_deg { "deg" } else { "rad" }
    ));
    s.push_str(":documentation\n");
    for d in &asf.documentation {
        check_text("documentation line", d)?;
        if d.is_empty() || d.starts_with(':') {
            return Err(AsfError::InvalidInput(format!("documentation line {d:?} is empty or starts with ':'")));
        }
        s.push_str(&format!("  {d}\n"));
    }
    let upper: Vec<String> = asf.root.order.iter().map(|d| d.name().to_ascii_uppercase()).collect();
    let [px, py, pz] = asf.root.position;
    let [ox, oy, oz] = asf.root.orientation;
    s.push_str(&format!(
        ":root\n  order {}\n  axis {}\n  position {px} {py} {pz}\n  orientation {ox} {oy} {oz}\n",
        upper.join(" "),
        asf.root.axis
    ));
    s.push_str(":bonedata\n");
    for b in &asf.bones {
        check_word("bone name", &b.name)?;
        let [dx, dy, dz] = b.direction;
        let [ax, ay, az] = b.axis;
        s.push_str(&format!(
            "  begin\n    id {}\n    name {}\n    direction {dx} {dy} {dz}\n    length {}\n    axis {ax} {ay} {az} {}\n",
            b.id, b.name, b.length, b.axis_order
        ));
        if !b.dofs.is_empty() {
            let names: Vec<&str> = b.dofs.iter().map(|d| d.name()).collect();
            s.push_str(&format!("    dof {}\n", names.join(" ")));
        }
        for (i, (lo, hi)) in b.limits.iter().enumerate() {
            s.push_str(&format!("{}({lo} {hi})\n", if i == 0 { "    limits " } else { "           " }));
        }
        s.push_str("  end\n");
    }
    s.push_str(":hierarchy\n  begin\n");
    for parent in std::iter::once(None).chain((0..asf.bones.len()).map(Some)) {
        let children: Vec<&str> = asf.bones.iter().filter(|b| b.parent == parent).map(|b| b.name.as_str()).collect();
        if children.is_empty() {
            continue;
        }
        let pname = parent.and_then(|p| asf.bones.get(p)).map_or("root", |b| b.name.as_str());
        s.push_str(&format!("    {pname} {}\n", children.join(" ")));
    }
    s.push_str("  end\n");
    out.write_all(s.as_bytes())?;
    Ok(())
}

/// Reads an AMC motion.
pub fn read_amc(text: &str) -> Result<Amc, AsfError> {
    let mut amc = Amc { fully_specified: false, degrees: true, frames: Vec::new() };
    for (n, l) in clean_lines(text) {
        if l.starts_with(':') {
            if !amc.frames.is_empty() {
                return Err(perr(n, format!("keyword {l:?} after the first frame")));
            }
            match l.to_ascii_uppercase().as_str() {
                ":FULLY-SPECIFIED" => amc.fully_specified = true,
                ":DEGREES" => amc.degrees = true,
                ":RADIANS" => amc.degrees = false,
                _ => return Err(perr(n, format!("unknown AMC keyword {l:?}"))),
            }
            continue;
        }
        let mut tokens = l.split_whitespace();
        let first = tokens.next().unwrap_or("");
        let rest: Vec<&str> = tokens.collect();
        if rest.is_empty() {
            match first.parse::<u32>() {
                Ok(number) => amc.frames.push(AmcFrame { number, values: Vec::new() }),
                Err(_) => return Err(perr(n, format!("bad frame number or bone line without values: {l:?}"))),
            }
            continue;
        }
        let Some(frame) = amc.frames.last_mut() else {
            return Err(perr(n, "bone values before the first frame number"));
        };
        let values = rest.iter().map(|t| number(t, n, first)).collect::<Result<Vec<f64>, _>>()?;
        frame.values.push((first.to_string(), values));
    }
    Ok(amc)
}

/// Writes an AMC. Reading the output back gives an equal [`Amc`].
pub fn write_amc<W: Write>(mut out: W, amc: &Amc) -> Result<(), AsfError> {
    let mut s = String::from("# AMC written by mocapd\n");
    if amc.fully_specified {
        s.push_str(":FULLY-SPECIFIED\n");
    }
    s.push_str(if amc.degrees { ":DEGREES\n" } else { ":RADIANS\n" });
    for f in &amc.frames {
        s.push_str(&format!("{}\n", f.number));
        for (name, values) in &f.values {
            check_word("bone name", name)?;
            if values.is_empty() {
                return Err(AsfError::InvalidInput(format!("bone {name:?} in frame {} has no values", f.number)));
            }
            s.push_str(name);
            for v in values {
                s.push_str(&format!(" {v}"));
            }
            s.push('\n');
        }
    }
    out.write_all(s.as_bytes())?;
    Ok(())
}

/// Checks that every frame's bone names exist in `asf` and carry as many values as their dofs
/// (and, for a `:FULLY-SPECIFIED` AMC, that every bone with dofs and the root appear).
pub fn validate_amc(asf: &Asf, amc: &Amc) -> Result<(), AsfError> {
    let index: HashMap<&str, usize> = asf.bones.iter().enumerate().map(|(i, b)| (b.name.as_str(), i)).collect();
    for f in &amc.frames {
        let present: std::collections::HashSet<&str> = f.values.iter().map(|(n, _)| n.as_str()).collect();
        for (name, values) in &f.values {
            let expected = if name == "root" {
                asf.root.order.len()
            } else {
                match index.get(name.as_str()).copied() {
                    Some(i) => asf.bones[i].dofs.len(),
                    None => return Err(AsfError::Mismatch(format!("frame {}: unknown bone {name:?}", f.number))),
                }
            };
            if values.len() != expected {
                return Err(AsfError::Mismatch(format!(
                    "frame {}: {name} has {} values, expected {expected}",
                    f.number,
                    values.len()
                )));
            }
        }
        if amc.fully_specified {
            let root_needed = !asf.root.order.is_empty();
            if root_needed && !present.contains("root") {
                return Err(AsfError::Mismatch(format!("frame {}: root is missing", f.number)));
            }
            if let Some(b) = asf.bones.iter().find(|b| !b.dofs.is_empty() && !present.contains(b.name.as_str())) {
                return Err(AsfError::Mismatch(format!("frame {}: bone {} is missing", f.number, b.name)));
            }
        }
    }
    Ok(())
}

pub(crate) fn axis_rotation(axis: char, angle: f64) -> Matrix3<f64> {
    let unit = match axis {
        'X' => Vector3::x_axis(),
        'Y' => Vector3::y_axis(),
        _ => Vector3::z_axis(),
    };
    *Rotation3::from_axis_angle(&unit, angle).matrix()
}

/// Rotation for Euler angles `a` (x, y, z) applied in `order` (first letter first):
/// for "XYZ" that is `Rz * Ry * Rx` on column vectors.
pub(crate) fn euler(a: [f64; 3], order: &str, to_rad: f64) -> Matrix3<f64> {
    let mut m = Matrix3::identity();
    for c in order.chars() {
        let angle = match c {
            'X' | 'x' => a[0],
            'Y' | 'y' => a[1],
            'Z' | 'z' => a[2],
            _ => continue,
        };
        m = axis_rotation(c.to_ascii_uppercase(), angle * to_rad) * m;
    }
    m
}

/// Motion from dof values: rotations composed in dof order (first dof applied first), translation
/// summed, length change summed. Missing values count as 0.
pub(crate) fn motion(dofs: &[Dof], values: &[f64], to_rad: f64) -> (Matrix3<f64>, Vector3<f64>, [bool; 3], f64) {
    let mut m = Matrix3::identity();
    let mut t = Vector3::zeros();
    let mut has_t = [false; 3];
    let mut dl = 0.0;
    for (i, d) in dofs.iter().enumerate() {
        let v = values.get(i).copied().unwrap_or(0.0);
        match d {
            Dof::Rx => m = axis_rotation('X', v * to_rad) * m,
            Dof::Ry => m = axis_rotation('Y', v * to_rad) * m,
            Dof::Rz => m = axis_rotation('Z', v * to_rad) * m,
            Dof::Tx | Dof::Ty | Dof::Tz => {
                let k = match d {
                    Dof::Tx => 0,
                    Dof::Ty => 1,
                    _ => 2,
                };
                t[k] += v;
                has_t[k] = true;
            }
            Dof::L => dl += v,
        }
    }
    (m, t, has_t, dl)
}

/// [`bone_world_positions_with`] with AMC angles in degrees (`:DEGREES`, the CMU files).
pub fn bone_world_positions(asf: &Asf, frame: &AmcFrame) -> Vec<[f64; 3]> {
    bone_world_positions_with(asf, frame, true)
}

/// Forward kinematics of one frame: the root position, then the end point of each bone (in
/// [`Asf::bones`] order), in file length units (not rescaled; see [`Asf::metres_per_unit`]).
///
/// With column vectors, for each bone: `C` = rotation of its `axis` angles in `axis_order`
/// (for "XYZ", `C = Rz * Ry * Rx`), `M` = product of its dof rotations from the frame in dof order
/// (first dof applied first; `rx ry rz` gives `M = Rz * Ry * Rx`), `L = C * M * C^-1` (the
/// Acclaim `C^-1 M C` for row vectors), and its global rotation `G = G_parent * L`, where the root
/// has `G_root = C_root * M_root * C_root^-1` from `:root orientation`/`axis` and the root's
/// rotation values in `:root order`. Then
/// `end = parent_end + G_parent * C * t + G * direction * (length + l)`, with `t` the bone's own
/// translation dofs (in its axis frame; 0 for CMU skeletons) and `l` its length dof (usually 0).
///
/// The root position is the frame's root translation for components with a TX/TY/TZ dof and the
/// ASF `position` for the others. Missing bones or values count as 0 (rest pose). Angles of the
/// AMC are in degrees when `degrees`, else radians; ASF angles follow `units.angle_deg`. Bones
/// not connected to the root (impossible after [`read_asf`]) get NaN coordinates.
pub fn bone_world_positions_with(asf: &Asf, frame: &AmcFrame, degrees: bool) -> Vec<[f64; 3]> {
    let amc_rad = if degrees { std::f64::consts::PI / 180.0 } else { 1.0 };
    let asf_rad = if asf.units.angle_deg { std::f64::consts::PI / 180.0 } else { 1.0 };
    let n = asf.bones.len();
    let root_values = frame.get("root").unwrap_or(&[]);
    let (m_root, t_root, has_t, _) = motion(&asf.root.order, root_values, amc_rad);
    let c_root = euler(asf.root.orientation, &asf.root.axis, asf_rad);
    let g_root = c_root * m_root * c_root.transpose();
    let mut root = Vector3::from(asf.root.position);
    for k in 0..3 {
        if has_t[k] {
            root[k] = t_root[k];
        }
    }
    let mut rot: Vec<Option<Matrix3<f64>>> = vec![None; n];
    let mut end: Vec<Option<Vector3<f64>>> = vec![None; n];
    let mut values_of: HashMap<&str, &[f64]> = HashMap::new();
    for (name, v) in &frame.values {
        values_of.entry(name.as_str()).or_insert(v.as_slice());
    }
    // Parents before children, whatever the bone order in the file.
    for i in topological_order(asf) {
        let b = &asf.bones[i];
        let (g_parent, p_end) = match b.parent {
            Some(p) => match (rot.get(p).copied().flatten(), end.get(p).copied().flatten()) {
                (Some(g), Some(e)) => (g, e),
                _ => continue,
            },
            None => (g_root, root),
        };
        let values = values_of.get(b.name.as_str()).copied().unwrap_or(&[]);
        let (m, t, _, dl) = motion(&b.dofs, values, amc_rad);
        let c = euler(b.axis, &b.axis_order, asf_rad);
        let g = g_parent * c * m * c.transpose();
        let e = p_end + g_parent * c * t + g * Vector3::from(b.direction) * (b.length + dl);
        rot[i] = Some(g);
        end[i] = Some(e);
    }
    std::iter::once([root.x, root.y, root.z])
        .chain(end.iter().map(|e| e.map_or([f64::NAN; 3], |e| [e.x, e.y, e.z])))
        .collect()
}

#[cfg(test)]
#[allow(clippy::float_cmp)] // exact round trips and exact values read from text are the point
mod tests {
    use super::*;
    use crate::formats::require_reference_data;

    use crate::formats::XorShift;

    const TWO_BONES: &str = "\
# two bones
:version 1.10
:name test
:units
  mass 1.0
  length 1.0
  angle deg
:documentation
  hand-made
:root
  order TX TY TZ RX RY RZ
  axis XYZ
  position 0 0 0
  orientation 0 0 0
:bonedata
  begin
    id 1
    name a
    direction 1 0 0
    length 2
    axis 0 0 90 XYZ
    dof rx ry rz
    limits (-inf inf)
           (-180 180) (-90.5 90)
  end
  begin
    id 2
    name b
    direction 0 1 0
    length 1
    axis 0 0 0 XYZ
    dof rz
  end
:hierarchy
  begin
    root a
    a b
  end
";

    const TWO_BONES_AMC: &str =
        ":FULLY-SPECIFIED\n:DEGREES\n1\nroot 1 2 3 0 0 90\na 90 0 0\nb 90\n2\nroot 0 0 0 0 0 0\na 0 0 0\nb 0\n";

    fn close(a: [f64; 3], b: [f64; 3]) -> bool {
        a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-12)
    }

    fn round_trip_asf(asf: &Asf) -> Asf {
        let mut out = Vec::new();
        write_asf(&mut out, asf).unwrap();
        read_asf(std::str::from_utf8(&out).unwrap()).unwrap()
    }

    fn round_trip_amc(amc: &Amc) -> Amc {
        let mut out = Vec::new();
        write_amc(&mut out, amc).unwrap();
        read_amc(std::str::from_utf8(&out).unwrap()).unwrap()
    }

    #[test]
    fn two_bone_parse_and_fk() {
        let asf = read_asf(TWO_BONES).unwrap();
        assert_eq!(asf.bones.len(), 2);
        assert_eq!(asf.bones[0].limits, vec![(f64::NEG_INFINITY, f64::INFINITY), (-180.0, 180.0), (-90.5, 90.0)]);
        assert_eq!(asf.bones[1].parent, Some(0));
        assert_eq!(asf.bones[0].parent, None);
        assert_eq!(asf.documentation, vec!["hand-made".to_string()]);
        let amc = read_amc(TWO_BONES_AMC).unwrap();
        validate_amc(&asf, &amc).unwrap();
        assert_eq!(amc.frames.len(), 2);
        // Frame 1, by hand (column vectors; Rz(90): x->y, y->-x; Ry(90): x->-z, z->x):
        // root at (1,2,3), G_root = Rz(90).
        // a: C = Rz(90), M = Rx(90); C M C^-1 = 90 deg about C*x = y, i.e. Ry(90).
        //    G_a = Rz(90) Ry(90); G_a * (2,0,0) = Rz(90) * (0,0,-2) = (0,0,-2) -> end (1,2,1).
        // b: C = I, M = Rz(90); G_b = G_a Rz(90); Rz(90)(0,1,0) = (-1,0,0); Ry(90)(-1,0,0) = (0,0,1);
        //    Rz(90)(0,0,1) = (0,0,1) -> end (1,2,2).
        let p = bone_world_positions(&asf, &amc.frames[0]);
        assert!(close(p[0], [1.0, 2.0, 3.0]), "{p:?}");
        assert!(close(p[1], [1.0, 2.0, 1.0]), "{p:?}");
        assert!(close(p[2], [1.0, 2.0, 2.0]), "{p:?}");
        // Frame 2: rest pose, ends are sums of direction * length.
        let p = bone_world_positions(&asf, &amc.frames[1]);
        assert!(close(p[1], [2.0, 0.0, 0.0]) && close(p[2], [2.0, 1.0, 0.0]), "{p:?}");
        // Radians give the same result.
        let mut rad = amc.clone();
        rad.degrees = false;
        for (name, v) in &mut rad.frames[0].values {
            let skip = if name == "root" { 3 } else { 0 };
            for x in v.iter_mut().skip(skip) {
                *x = x.to_radians();
            }
        }
        let q = rad.world_positions(&asf);
        assert!(close(q[0][2], [1.0, 2.0, 2.0]), "{q:?}");
        assert_eq!(round_trip_asf(&asf), asf);
        assert_eq!(round_trip_amc(&amc), amc);
        assert_eq!(round_trip_amc(&rad), rad);
        let mut out = Vec::new();
        write_asf(&mut out, &asf).unwrap();
        let text = String::from_utf8(out).unwrap();
        for line in
            ["    limits (-inf inf)\n", "           (-90.5 90)\n", "    axis 0 0 90 XYZ\n", "    root a\n    a b\n"]
        {
            assert!(text.contains(line), "{line:?} not in\n{text}");
        }
        let mut out = Vec::new();
        write_amc(&mut out, &amc).unwrap();
        let text = String::from_utf8(out).unwrap();
        assert!(
            text.ends_with(
                ":FULLY-SPECIFIED\n:DEGREES\n1\nroot 1 2 3 0 0 90\na 90 0 0\nb 90\n2\nroot 0 0 0 0 0 0\na 0 0 0\nb 0\n"
            ),
            "{text}"
        );
    }

    fn reference(asf: &str, amc: &str) -> Option<(String, String)> {
        let dir = require_reference_data()?.join("asf-amc");
        Some((std::fs::read_to_string(dir.join(asf)).unwrap(), std::fs::read_to_string(dir.join(amc)).unwrap()))
    }

    // Frame counts read from the files (frame-number lines 1..N, 30 lines each after a 3-line
    // header). The data README says 342/505/590; the files hold one more frame each.
    const PAIRS: [(&str, &str, usize, usize); 3] = [
        ("cmu_02.asf", "cmu_02_01.amc", 30, 343),
        ("charleston.asf", "charleston1.amc", 30, 506),
        ("pirouette.asf", "pirouette.amc", 30, 591),
    ];

    #[test]
    fn cmu_pairs_read_round_trip_and_fk() {
        for (asf_name, amc_name, bones, frames) in PAIRS {
            let Some((asf_text, amc_text)) = reference(asf_name, amc_name) else { return };
            let asf = read_asf(&asf_text).unwrap();
            let amc = read_amc(&amc_text).unwrap();
            assert_eq!(asf.bones.len(), bones, "{asf_name}");
            assert_eq!(amc.frames.len(), frames, "{amc_name}");
            assert_eq!(asf.version, "1.10");
            assert_eq!(asf.units, AsfUnits { mass: 1.0, length: 0.45, angle_deg: true });
            assert_eq!(asf.root.order, vec![Dof::Tx, Dof::Ty, Dof::Tz, Dof::Rx, Dof::Ry, Dof::Rz]);
            assert!(amc.fully_specified && amc.degrees);
            assert_eq!(amc.frames[0].number, 1);
            assert_eq!(amc.frames[frames - 1].number, frames as u32);
            // root + the 28 bones with dofs (lhipjoint and rhipjoint have none).
            assert!(amc.frames.iter().all(|f| f.values.len() == 29), "{amc_name}");
            validate_amc(&asf, &amc).unwrap();
            let lfemur = asf.bone_index("lfemur").unwrap();
            assert_eq!(asf.bones[lfemur].parent, asf.bone_index("lhipjoint"));
            assert_eq!(asf.bones[lfemur].dofs, vec![Dof::Rx, Dof::Ry, Dof::Rz]);
            assert_eq!(asf.bones[asf.bone_index("lowerback").unwrap()].parent, None);
            assert_eq!(round_trip_asf(&asf), asf);
            assert_eq!(round_trip_amc(&amc), amc);
            for f in &amc.frames {
                let p = bone_world_positions(&asf, f);
                assert_eq!(p.len(), bones + 1);
                let r = f.get("root").unwrap();
                assert_eq!(p[0], [r[0], r[1], r[2]]);
                for (i, b) in asf.bones.iter().enumerate() {
                    let parent = b.parent.map_or(p[0], |q| p[q + 1]);
                    let d: f64 = (0..3).map(|k| (p[i + 1][k] - parent[k]).powi(2)).sum::<f64>().sqrt();
                    // The files give directions to 6 digits, so |direction| is 1 only to ~1e-6;
                    // rotations preserve length * |direction| to rounding.
                    let norm = b.direction.iter().map(|v| v * v).sum::<f64>().sqrt();
                    assert!((norm - 1.0).abs() < 1e-5, "{asf_name} bone {}", b.name);
                    assert!((d - b.length * norm).abs() < 1e-9, "{amc_name} frame {} bone {}", f.number, b.name);
                }
            }
        }
    }

    #[test]
    fn cmu_first_frame_spot_values() {
        let Some((asf_text, amc_text)) = reference("cmu_02.asf", "cmu_02_01.amc") else { return };
        let asf = read_asf(&asf_text).unwrap();
        let amc = read_amc(&amc_text).unwrap();
        let lfemur = &asf.bones[asf.bone_index("lfemur").unwrap()];
        assert_eq!(lfemur.direction, [0.34202, -0.939693, 0.0]);
        assert_eq!(lfemur.length, 7.59371);
        assert_eq!(lfemur.axis, [0.0, 0.0, 20.0]);
        assert_eq!(lfemur.limits, vec![(-160.0, 20.0), (-70.0, 70.0), (-60.0, 70.0)]);
        assert_eq!(amc.frames[0].get("root").unwrap(), &[10.4194, 16.7048, -30.1003, -2.48972, -9.82194, -3.00914]);
        assert_eq!(amc.frames[0].get("rclavicle").unwrap(), &[-1.6201e-14, -1.43125e-14]);
        // Rest pose: each bone end is the parent end plus direction * length.
        let rest = AmcFrame { number: 0, values: Vec::new() };
        let p = bone_world_positions(&asf, &rest);
        for (i, b) in asf.bones.iter().enumerate() {
            let parent = b.parent.map_or(p[0], |q| p[q + 1]);
            for k in 0..3 {
                assert!((p[i + 1][k] - parent[k] - b.direction[k] * b.length).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn cmu_walk_is_upright_and_the_feet_reach_the_floor() {
        let Some((asf_text, amc_text)) = reference("cmu_02.asf", "cmu_02_01.amc") else { return };
        let asf = read_asf(&asf_text).unwrap();
        let amc = read_amc(&amc_text).unwrap();
        let [head, ltoes, rtoes] = ["head", "ltoes", "rtoes"].map(|n| asf.bone_index(n).unwrap() + 1);
        let mut lowest = f64::INFINITY;
        for p in amc.world_positions(&asf) {
            assert!(p[head][1] > p[0][1] + 5.0 && p[ltoes][1] < p[0][1] - 5.0 && p[rtoes][1] < p[0][1] - 5.0);
            lowest = lowest.min(p[ltoes][1]).min(p[rtoes][1]);
        }
        // Y is up in CMU data and the floor is y = 0; 1 unit = 1/0.45 inch, so 0.5 units is about 2.8 cm.
        // (Measured: -0.054.) A wrong rotation convention would not put the toes on the floor.
        assert!(lowest.abs() < 0.5, "lowest toe height {lowest}");
    }

    fn line_of(e: AsfError) -> usize {
        match e {
            AsfError::Parse { line, .. } => line,
            other => panic!("expected a parse error, got {other}"),
        }
    }

    #[test]
    fn malformed_asf_and_amc_give_line_numbers() {
        let bad_number = TWO_BONES.replace("length 2\n", "length 2x\n");
        assert_eq!(line_of(read_asf(&bad_number).unwrap_err()), 20);
        let unknown_section = TWO_BONES.replace(":documentation", ":skin");
        assert_eq!(line_of(read_asf(&unknown_section).unwrap_err()), 8);
        let missing = TWO_BONES.replace("    a b\n", "");
        let e = read_asf(&missing).unwrap_err();
        assert!(e.to_string().contains("missing from the hierarchy"), "{e}");
        assert_eq!(line_of(e), 26);
        let unknown_child = TWO_BONES.replace("    a b\n", "    a b c\n");
        assert_eq!(line_of(read_asf(&unknown_child).unwrap_err()), 37);
        let cycle = TWO_BONES.replace("    root a\n", "    b a\n");
        assert!(read_asf(&cycle).unwrap_err().to_string().contains("cycle"));
        let truncated = &TWO_BONES[..TWO_BONES.find("    dof rz").unwrap()];
        let e = read_asf(truncated).unwrap_err();
        assert!(e.to_string().contains("unexpected end of input"), "{e}");
        assert_eq!(line_of(e), 32);
        let limits = TWO_BONES.replace("(-90.5 90)", "(-90.5 90");
        assert_eq!(line_of(read_asf(&limits).unwrap_err()), 24);
        let amc_bad = TWO_BONES_AMC.replace("a 90 0 0", "a 90 zero 0");
        assert_eq!(line_of(read_amc(&amc_bad).unwrap_err()), 5);
        assert_eq!(line_of(read_amc(":FOO\n").unwrap_err()), 1);
        assert_eq!(line_of(read_amc("root 1 2\n").unwrap_err()), 1);
        assert_eq!(line_of(read_amc("1\nroot 1 nan\n").unwrap_err()), 2);
        // Truncated mid-frame: parses, but no longer fits the skeleton.
        let asf = read_asf(TWO_BONES).unwrap();
        let cut = read_amc(&TWO_BONES_AMC[..TWO_BONES_AMC.find("a 90").unwrap() + 4]).unwrap();
        assert!(matches!(validate_amc(&asf, &cut), Err(AsfError::Mismatch(_))));
    }

    fn mutate(rng: &mut XorShift, base: &[u8]) -> Vec<u8> {
        let mut data = base.to_vec();
        const PIECES: [&[u8]; 12] =
            [b"(", b")", b"\n", b" ", b"#", b":", b"begin\n", b"end\n", b"-inf", b"1e999", b"root ", b"nan"];
        for _ in 0..1 + rng.below(6) {
            if data.is_empty() {
                break;
            }
            let at = rng.below(data.len());
            match rng.below(5) {
                0 => data[at] = rng.next() as u8,
                1 => {
                    data.remove(at);
                }
                2 => data.truncate(at),
                3 => {
                    let piece = PIECES[rng.below(PIECES.len())];
                    data.splice(at..at, piece.iter().copied());
                }
                _ => {
                    let end = (at + rng.below(200)).min(data.len());
                    data.drain(at..end);
                }
            }
        }
        data
    }

    #[test]
    fn fuzz_mutated_reference_files_never_panic() {
        let mut texts = vec![(TWO_BONES.to_string(), TWO_BONES_AMC.to_string())];
        if let Some(dir) = require_reference_data() {
            let dir = dir.join("asf-amc");
            for (a, m, _, _) in PAIRS {
                let amc = std::fs::read_to_string(dir.join(m)).unwrap();
                // A few frames are enough; the mutations act anywhere.
                let short: String = amc.lines().take(200).map(|l| format!("{l}\n")).collect();
                texts.push((std::fs::read_to_string(dir.join(a)).unwrap(), short));
            }
        }
        let mut rng = XorShift(0x5EED_A5F0_A3C0_0001);
        let mut parsed = 0;
        for round in 0..3000 {
            let (asf_text, amc_text) = &texts[round % texts.len()];
            let asf_bytes = mutate(&mut rng, asf_text.as_bytes());
            let amc_bytes = mutate(&mut rng, amc_text.as_bytes());
            let asf_s = String::from_utf8_lossy(&asf_bytes);
            let amc_s = String::from_utf8_lossy(&amc_bytes);
            let asf = read_asf(&asf_s);
            let amc = read_amc(&amc_s);
            if let Ok(asf) = &asf {
                parsed += 1;
                let mut out = Vec::new();
                if write_asf(&mut out, asf).is_ok() {
                    assert_eq!(&read_asf(std::str::from_utf8(&out).unwrap()).unwrap(), asf);
                }
            }
            if let Ok(amc) = &amc {
                let mut out = Vec::new();
                if write_amc(&mut out, amc).is_ok() {
                    assert_eq!(&read_amc(std::str::from_utf8(&out).unwrap()).unwrap(), amc);
                }
            }
            if let (Ok(asf), Ok(amc)) = (&asf, &amc) {
                let _ = validate_amc(asf, amc);
                for f in amc.frames.iter().take(3) {
                    let p = bone_world_positions(asf, f);
                    assert_eq!(p.len(), asf.bones.len() + 1);
                }
            }
        }
        assert!(parsed > 0);
    }
}
