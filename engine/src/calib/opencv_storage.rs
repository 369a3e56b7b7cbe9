//! OpenCV FileStorage camera files, YAML and XML: a small tolerant reader of the subset OpenCV writes,
//! the camera and stereo keys on top of it, and a writer of the same layout.
//!
//! What is read (both syntaxes give the same [`Node`] tree):
//! - YAML (`%YAML:1.0`, `---`): a top-level block map of scalars (integers, reals including `.Inf` and
//!   `.Nan`, plain or quoted strings), flow sequences and maps (`[ ... ]`, `{ ... }`, which may span
//!   lines), block sequences (`- item`), nested block maps, and `!!opencv-matrix` maps with
//!   `rows`/`cols`/`dt`/`data`. Comments (`#`) are skipped; other tags are ignored.
//! - XML (`<opencv_storage>`): elements holding text (whitespace-separated scalars, quoted strings) or
//!   child elements (a map, or a sequence when every child is `<_>`), and
//!   `type_id="opencv-matrix"` elements with `<rows>`, `<cols>`, `<dt>`, `<data>`.
//!
//! Camera keys (a single camera, as OpenCV's `calibration` sample writes, e.g. `left_intrinsics.yml`):
//! `camera_matrix` (3x3), `distortion_coefficients` (4, 5, 8, 12 or 14 values, OpenCV order; mocapd
//! uses the first five and requires the rest to be zero), `image_width`, `image_height`, and
//! optionally `R` (3x3 or a 3-element rotation vector) and `T` (3 values): the pose, `p_camera = R
//! p_world + T` (identity when absent).
//!
//! Stereo keys (as OpenCV's `stereo_calib` sample and `stereoCalibrate` name them): `M1`, `D1`, `M2`,
//! `D2` (`K1`/`K2` also accepted for `M1`/`M2`), `R`, `T` with `p_camera2 = R p_camera1 + T`. The first
//! camera is the world frame of the pair; `T` is in whatever unit the calibration used. The sample
//! writes its intrinsics and extrinsics to two files: read both and [`Storage::extend`] one with the
//! other.
//!
//! Numbers are written with 17 significant digits, so writing then reading gives the same `f64`s.
//! Malformed input gives a [`StorageError`] with the line number; the reader never panics.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::camera::{CameraFromWorld, CameraModel, Distortion, Intrinsics};

/// Deepest nesting of maps and sequences accepted (OpenCV's camera files nest two levels).
pub const MAX_DEPTH: usize = 64;

/// Errors reading or interpreting a FileStorage file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StorageError {
    /// The text is not well-formed FileStorage YAML/XML.
    #[error("line {line}: {message}")]
    Syntax {
        /// 1-based line number.
        line: usize,
        /// What is wrong and what to do.
        message: String,
    },
    /// A key the camera needs is absent.
    #[error("no {key} in {source_name}: {hint}")]
    Missing {
        /// The missing key.
        key: String,
        /// Where it was looked for (the caller's name for the text, e.g. the file name).
        source_name: String,
        /// What the file should contain.
        hint: String,
    },
    /// A key is present but its value cannot be used.
    #[error("{source_name}: line {line}: key `{key}`: {detail}")]
    Invalid {
        /// Where (the caller's name for the text).
        source_name: String,
        /// Line of the key.
        line: usize,
        /// The key.
        key: String,
        /// What is wrong.
        detail: String,
    },
}

fn syntax(line: usize, message: impl Into<String>) -> StorageError {
    StorageError::Syntax { line, message: message.into() }
}

/// An OpenCV matrix (`!!opencv-matrix` / `type_id="opencv-matrix"`), data row-major as `f64`.
#[derive(Debug, Clone, PartialEq)]
pub struct Mat {
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// OpenCV element type code: `d` (f64), `f` (f32), `i`, `u`, `s`, `w`, `c`, optionally prefixed by
    /// a channel count (`3d`).
    pub dt: String,
    /// `rows * cols * channels` values, row-major, channels interleaved.
    pub data: Vec<f64>,
}

impl Mat {
    /// Element `(r, c)` of a single-channel matrix.
    pub fn at(&self, r: usize, c: usize) -> Option<f64> {
        if r < self.rows && c < self.cols {
            self.data.get(r * self.cols + c).copied()
        } else {
            None
        }
    }
}

/// A value in a FileStorage file.
#[derive(Debug, Clone, PartialEq)]
pub enum Node {
    /// An integer.
    Int(i64),
    /// A real number.
    Real(f64),
    /// A string (quotes removed, escapes decoded); also an empty value.
    Str(String),
    /// A sequence.
    Seq(Vec<Node>),
    /// A map, in file order.
    Map(Vec<Entry>),
    /// An OpenCV matrix.
    Mat(Mat),
}

impl Node {
    /// The number, for an integer or a real.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Node::Int(i) => Some(*i as f64),
            Node::Real(r) => Some(*r),
            _ => None,
        }
    }
    /// The integer.
    pub fn as_i64(&self) -> Option<i64> {
        match self {
            Node::Int(i) => Some(*i),
            _ => None,
        }
    }
    /// The string.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Node::Str(s) => Some(s),
            _ => None,
        }
    }
    /// The matrix.
    pub fn as_mat(&self) -> Option<&Mat> {
        match self {
            Node::Mat(m) => Some(m),
            _ => None,
        }
    }
    /// The items of a sequence; a lone scalar counts as a one-item sequence (XML cannot tell them
    /// apart, and OpenCV's own reader does the same).
    pub fn items(&self) -> &[Node] {
        match self {
            Node::Seq(items) => items,
            other => std::slice::from_ref(other),
        }
    }
    /// The strings of a sequence of strings (e.g. an image list), `None` if an item is not a string.
    pub fn strings(&self) -> Option<Vec<&str>> {
        self.items().iter().map(Node::as_str).collect()
    }
    /// A key of a map.
    pub fn get(&self, key: &str) -> Option<&Entry> {
        match self {
            Node::Map(entries) => entries.iter().find(|e| e.key == key),
            _ => None,
        }
    }
}

/// A key of a map with its value and the line the key is on.
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    /// The key.
    pub key: String,
    /// 1-based line of the key.
    pub line: usize,
    /// The value.
    pub node: Node,
}

/// The top-level map of a FileStorage file.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Storage {
    /// Top-level keys, in file order.
    pub entries: Vec<Entry>,
}

impl Storage {
    /// The entry of a top-level key.
    pub fn get(&self, key: &str) -> Option<&Entry> {
        self.entries.iter().find(|e| e.key == key)
    }
    /// Append the keys of `other` that this storage does not have (e.g. OpenCV's `extrinsics.yml`
    /// after `intrinsics.yml`).
    pub fn extend(&mut self, other: Storage) {
        for e in other.entries {
            if self.get(&e.key).is_none() {
                self.entries.push(e);
            }
        }
    }
}

/// Which syntax to write.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// `%YAML:1.0`.
    Yaml,
    /// `<opencv_storage>`.
    Xml,
}

/// Two cameras calibrated together: `left` is the world frame of the pair (identity pose when read),
/// `right.camera_from_world` is OpenCV's `[R | T]`.
#[derive(Debug, Clone, PartialEq)]
pub struct StereoPair {
    /// First camera (`M1`, `D1`).
    pub left: CameraModel,
    /// Second camera (`M2`, `D2`, pose `R`, `T`).
    pub right: CameraModel,
}

// ------------------------------------------------------------------------------------------------
// Reading: syntax detection
// ------------------------------------------------------------------------------------------------

/// Read a FileStorage file, YAML or XML (chosen by the first non-blank character: `<` is XML).
pub fn read_storage(text: &str) -> Result<Storage, StorageError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    if text.trim_start().starts_with('<') {
        read_xml(text)
    } else {
        read_yaml(text)
    }
}

// ------------------------------------------------------------------------------------------------
// YAML
// ------------------------------------------------------------------------------------------------

struct Line<'a> {
    no: usize,
    indent: usize,
    text: &'a str,
}

/// Read FileStorage YAML.
pub fn read_yaml(text: &str) -> Result<Storage, StorageError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines = Vec::new();
    let mut in_document = false;
    for (i, raw) in text.lines().enumerate() {
        let no = i + 1;
        let raw = raw.strip_suffix('\r').unwrap_or(raw);
        let body = strip_comment(raw);
        let trimmed = body.trim_start_matches(' ');
        if trimmed.trim().is_empty() {
            continue;
        }
        let indent = body.len() - trimmed.len();
        if trimmed.starts_with('\t') {
            return Err(syntax(no, "tab in indentation: YAML indents with spaces only"));
        }
        if indent == 0 && trimmed.starts_with('%') {
            if in_document || !lines.is_empty() {
                return Err(syntax(no, "directive after the document start: a second document is not supported"));
            }
            continue;
        }
        if indent == 0 && (trimmed.trim_end() == "---" || trimmed.starts_with("--- ")) {
            if in_document || !lines.is_empty() {
                return Err(syntax(no, "second `---`: only one document per file is supported"));
            }
            in_document = true;
            let rest = trimmed[3..].trim();
            if !rest.is_empty() {
                // `--- !!opencv-...` tags on the document; nothing else is written after `---` by OpenCV.
                if !rest.starts_with('!') {
                    return Err(syntax(no, "content after `---`: put the first key on its own line"));
                }
            }
            continue;
        }
        if indent == 0 && trimmed.trim_end() == "..." {
            break;
        }
        lines.push(Line { no, indent, text: trimmed.trim_end() });
    }
    let mut p = YamlParser { lines, pos: 0 };
    if p.lines.is_empty() {
        return Ok(Storage::default());
    }
    let first = &p.lines[0];
    if first.text.starts_with('{') {
        // A flow map as the whole document.
        let (no, text) = (first.no, first.text);
        p.pos = 1;
        let node = p.flow_value(no, text, 0)?;
        if p.pos < p.lines.len() {
            return Err(syntax(p.lines[p.pos].no, "text after the top-level map"));
        }
        return match node {
            Node::Map(entries) => Ok(Storage { entries }),
            _ => Err(syntax(1, "the top level must be a map")),
        };
    }
    if first.indent != 0 || is_seq_item(first.text) {
        return Err(syntax(first.no, "the top level must be a map of `key: value` lines starting in column 1"));
    }
    let entries = p.block_map(0, 0)?;
    if let Some(l) = p.lines.get(p.pos) {
        return Err(syntax(l.no, "unexpected indentation: this line belongs to no key"));
    }
    Ok(Storage { entries })
}

/// Where a scan is inside a quoted string: `"..."` with `\\` escapes, or `'...'` without.
#[derive(Default)]
struct Quotes {
    quote: Option<char>,
    escape: bool,
}

impl Quotes {
    /// Feed `c` if the scan is inside quotes (true: `c` belongs to the string, closing it maybe);
    /// false when outside, for the caller to look at.
    fn inside(&mut self, c: char) -> bool {
        let Some(q) = self.quote else { return false };
        if self.escape {
            self.escape = false;
        } else if c == '\\' && q == '"' {
            self.escape = true;
        } else if c == q {
            self.quote = None;
        }
        true
    }

    /// Open a string if `c` is a quote character.
    fn open(&mut self, c: char) -> bool {
        let quote = c == '"' || c == '\'';
        if quote {
            self.quote = Some(c);
        }
        quote
    }
}

/// The line without a `#` comment (a `#` at the start or after a blank, outside quotes).
fn strip_comment(line: &str) -> &str {
    let bytes = line.as_bytes();
    let mut quotes = Quotes::default();
    for (i, c) in line.char_indices() {
        if quotes.inside(c) || quotes.open(c) {
            continue;
        }
        if c == '#' && (i == 0 || bytes[i - 1] == b' ' || bytes[i - 1] == b'\t') {
            return &line[..i];
        }
    }
    line
}

fn is_seq_item(text: &str) -> bool {
    text == "-" || text.starts_with("- ")
}

/// Split `key: rest` at the first `:` followed by a blank or the end of line, outside quotes (a quote
/// opens a key only as its first character); `None` for flow text (`[`, `{`) and lines without one.
fn split_key(text: &str) -> Option<(&str, &str)> {
    if text.starts_with(['[', '{']) {
        return None;
    }
    let bytes = text.as_bytes();
    let mut quotes = Quotes::default();
    for (i, c) in text.char_indices() {
        if quotes.inside(c) || (i == 0 && quotes.open(c)) {
            continue;
        }
        if c == ':' && (i + 1 == bytes.len() || bytes[i + 1] == b' ') {
            return Some((&text[..i], &text[i + 1..]));
        }
    }
    None
}

struct YamlParser<'a> {
    lines: Vec<Line<'a>>,
    pos: usize,
}

impl<'a> YamlParser<'a> {
    /// Entries of a block map whose keys are at `indent`; stops at a line indented less.
    fn block_map(&mut self, indent: usize, depth: usize) -> Result<Vec<Entry>, StorageError> {
        if depth > MAX_DEPTH {
            return Err(syntax(self.lines.get(self.pos).map_or(0, |l| l.no), "nesting deeper than 64 levels"));
        }
        let mut entries: Vec<Entry> = Vec::new();
        while let Some(line) = self.lines.get(self.pos) {
            if line.indent < indent {
                break;
            }
            let (no, text) = (line.no, line.text);
            if line.indent > indent {
                return Err(syntax(no, "unexpected indentation: align keys of the same map"));
            }
            if is_seq_item(text) {
                return Err(syntax(no, "a sequence item `- ...` where a `key: value` was expected"));
            }
            let Some((raw_key, rest)) = split_key(text) else {
                return Err(syntax(no, format!("expected `key: value`, found `{}`", clip(text))));
            };
            let key = parse_key(raw_key.trim(), no)?;
            if let Some(first) = entries.iter().find(|e| e.key == key) {
                return Err(syntax(no, format!("key `{key}` appears twice (first on line {})", first.line)));
            }
            self.pos += 1;
            let node = self.value(no, rest.trim(), indent, depth, true)?;
            entries.push(Entry { key, line: no, node });
        }
        Ok(entries)
    }

    /// Items of a block sequence whose `-` are at `indent`.
    fn block_seq(&mut self, indent: usize, depth: usize) -> Result<Vec<Node>, StorageError> {
        if depth > MAX_DEPTH {
            return Err(syntax(self.lines.get(self.pos).map_or(0, |l| l.no), "nesting deeper than 64 levels"));
        }
        let mut items = Vec::new();
        while let Some(line) = self.lines.get(self.pos) {
            if line.indent < indent {
                break;
            }
            let (no, text) = (line.no, line.text);
            if line.indent > indent || !is_seq_item(text) {
                return Err(syntax(no, "expected a sequence item `- ...` aligned with the previous one"));
            }
            let after = text[1..].trim_start();
            if !after.is_empty() && split_key(after).is_some() && !after.starts_with('!') {
                // `- key: value`: a map whose first key is on the item line.
                let offset = text.len() - after.len();
                let new_indent = indent + offset;
                self.lines[self.pos] = Line { no, indent: new_indent, text: after };
                let entries = self.block_map(new_indent, depth + 1)?;
                items.push(Node::Map(entries));
            } else {
                self.pos += 1;
                items.push(self.value(no, after, indent, depth, false)?);
            }
        }
        Ok(items)
    }

    /// The value after `key:` (or `-`) on line `no`, whose key is at `indent`. The key's line has been
    /// consumed.
    fn value(
        &mut self,
        no: usize,
        rest: &'a str,
        indent: usize,
        depth: usize,
        in_map: bool,
    ) -> Result<Node, StorageError> {
        let (tag, rest) = if rest.starts_with('!') {
            let end = rest.find(' ').unwrap_or(rest.len());
            (Some(&rest[..end]), rest[end..].trim_start())
        } else {
            (None, rest)
        };
        let node = if rest.is_empty() {
            match self.lines.get(self.pos) {
                Some(next) if next.indent > indent => {
                    let child_indent = next.indent;
                    if is_seq_item(next.text) {
                        Node::Seq(self.block_seq(child_indent, depth + 1)?)
                    } else {
                        Node::Map(self.block_map(child_indent, depth + 1)?)
                    }
                }
                // `- ` items may sit at the key's own indentation (`key:\n- a\n- b`).
                Some(next) if in_map && next.indent == indent && is_seq_item(next.text) && tag.is_none() => {
                    Node::Seq(self.block_seq(indent, depth + 1)?)
                }
                _ => Node::Str(String::new()),
            }
        } else if rest.starts_with('[') || rest.starts_with('{') {
            self.flow_value(no, rest, depth)?
        } else {
            scalar(rest, no)?
        };
        apply_tag(tag, node, no)
    }

    /// A flow collection starting at `rest` on line `no`, continued on the following lines until its
    /// brackets close.
    fn flow_value(&mut self, no: usize, rest: &'a str, depth: usize) -> Result<Node, StorageError> {
        let mut pieces: Vec<(usize, &str)> = vec![(no, rest)];
        let mut state = FlowBalance::default();
        state.feed(rest);
        while !state.closed() {
            let Some(next) = self.lines.get(self.pos) else {
                return Err(syntax(no, "unclosed `[` or `{`: the file ended before it was closed"));
            };
            pieces.push((next.no, next.text));
            state.feed(next.text);
            self.pos += 1;
        }
        let mut flow = FlowParser { pieces, piece: 0, at: 0 };
        let node = flow.node(depth)?;
        flow.skip_ws();
        if let Some((line, c)) = flow.peek() {
            return Err(syntax(line, format!("unexpected `{c}` after the closing bracket")));
        }
        Ok(node)
    }
}

/// Bracket depth of flow text, outside quotes.
#[derive(Default)]
struct FlowBalance {
    depth: i64,
    started: bool,
    quotes: Quotes,
}

impl FlowBalance {
    fn feed(&mut self, text: &str) {
        // A string may go on to the next line; an escape may not.
        self.quotes.escape = false;
        for c in text.chars() {
            if self.quotes.inside(c) || self.quotes.open(c) {
                continue;
            }
            match c {
                '[' | '{' => {
                    self.depth += 1;
                    self.started = true;
                }
                ']' | '}' => self.depth -= 1,
                _ => {}
            }
        }
    }
    fn closed(&self) -> bool {
        self.started && self.depth <= 0 && self.quotes.quote.is_none()
    }
}

/// Character-level parser of a flow collection spread over lines.
struct FlowParser<'a> {
    pieces: Vec<(usize, &'a str)>,
    piece: usize,
    at: usize,
}

impl FlowParser<'_> {
    fn peek(&self) -> Option<(usize, char)> {
        let mut piece = self.piece;
        let mut at = self.at;
        while let Some(&(no, text)) = self.pieces.get(piece) {
            if let Some(c) = text.get(at..).and_then(|s| s.chars().next()) {
                return Some((no, c));
            }
            piece += 1;
            at = 0;
        }
        None
    }
    fn line(&self) -> usize {
        self.pieces.get(self.piece).or(self.pieces.last()).map_or(0, |p| p.0)
    }
    /// The character at the cursor on the current line (`None` at the line's end).
    fn cur(&self) -> Option<char> {
        let &(_, text) = self.pieces.get(self.piece)?;
        text.get(self.at..).and_then(|s| s.chars().next())
    }
    /// Advance over one character; a line end counts as a blank.
    fn bump(&mut self) -> Option<char> {
        self.pieces.get(self.piece)?;
        match self.cur() {
            Some(c) => {
                self.at += c.len_utf8();
                Some(c)
            }
            None => {
                self.piece += 1;
                self.at = 0;
                Some(' ')
            }
        }
    }
    /// Skip blanks and line ends.
    fn skip_ws(&mut self) {
        while self.piece < self.pieces.len() {
            match self.cur() {
                Some(' ' | '\t') => self.at += 1,
                None => {
                    self.piece += 1;
                    self.at = 0;
                }
                Some(_) => break,
            }
        }
    }

    fn node(&mut self, depth: usize) -> Result<Node, StorageError> {
        if depth > MAX_DEPTH {
            return Err(syntax(self.line(), "nesting deeper than 64 levels"));
        }
        self.skip_ws();
        let Some((no, c)) = self.peek() else {
            return Err(syntax(self.line(), "a value is missing before the end of the file"));
        };
        match c {
            '[' => {
                self.bump();
                let mut items = Vec::new();
                loop {
                    self.skip_ws();
                    match self.peek() {
                        Some((_, ']')) => {
                            self.bump();
                            return Ok(Node::Seq(items));
                        }
                        None => return Err(syntax(no, "unclosed `[`")),
                        _ => {}
                    }
                    items.push(self.node(depth + 1)?);
                    self.skip_ws();
                    match self.peek() {
                        Some((_, ',')) => {
                            self.bump();
                        }
                        Some((_, ']')) => {}
                        Some((l, c)) => return Err(syntax(l, format!("expected `,` or `]`, found `{c}`"))),
                        None => return Err(syntax(no, "unclosed `[`")),
                    }
                }
            }
            '{' => {
                self.bump();
                let mut entries: Vec<Entry> = Vec::new();
                loop {
                    self.skip_ws();
                    match self.peek() {
                        Some((_, '}')) => {
                            self.bump();
                            return Ok(Node::Map(entries));
                        }
                        None => return Err(syntax(no, "unclosed `{`")),
                        _ => {}
                    }
                    let key_line = self.line();
                    let raw = self.token(&[':', ',', '}', ']'])?;
                    let key = parse_key(raw.trim(), key_line)?;
                    self.skip_ws();
                    match self.bump() {
                        Some(':') => {}
                        _ => return Err(syntax(key_line, format!("expected `:` after key `{}`", clip(&key)))),
                    }
                    if let Some(first) = entries.iter().find(|e| e.key == key) {
                        return Err(syntax(
                            key_line,
                            format!("key `{key}` appears twice (first on line {})", first.line),
                        ));
                    }
                    let node = self.node(depth + 1)?;
                    entries.push(Entry { key, line: key_line, node });
                    self.skip_ws();
                    match self.peek() {
                        Some((_, ',')) => {
                            self.bump();
                        }
                        Some((_, '}')) => {}
                        Some((l, c)) => return Err(syntax(l, format!("expected `,` or `}}`, found `{c}`"))),
                        None => return Err(syntax(no, "unclosed `{`")),
                    }
                }
            }
            '!' => {
                let tag = self.token(&[' ', ',', ']', '}', '[', '{'])?;
                let node = self.node(depth + 1)?;
                apply_tag(Some(&tag), node, no)
            }
            ']' | '}' | ',' => Err(syntax(no, format!("a value is missing before `{c}`"))),
            _ => {
                let text = self.token(&[',', ']', '}'])?;
                scalar(text.trim(), no)
            }
        }
    }

    /// Raw text up to (not including) one of `stops` outside quotes; stays on one line.
    fn token(&mut self, stops: &[char]) -> Result<String, StorageError> {
        let start_line = self.line();
        let mut out = String::new();
        let mut quotes = Quotes::default();
        while let Some(&(_, text)) = self.pieces.get(self.piece) {
            let Some(c) = text.get(self.at..).and_then(|s| s.chars().next()) else {
                if quotes.quote.is_some() {
                    return Err(syntax(start_line, "a quoted string does not end on its line"));
                }
                break;
            };
            if !quotes.inside(c) {
                if stops.contains(&c) {
                    break;
                }
                if out.trim().is_empty() {
                    quotes.open(c);
                }
            }
            out.push(c);
            self.at += c.len_utf8();
        }
        Ok(out)
    }
}

fn clip(s: &str) -> String {
    let mut out: String = s.chars().take(40).collect();
    if s.chars().nth(40).is_some() {
        out.push_str("...");
    }
    out
}

fn parse_key(raw: &str, line: usize) -> Result<String, StorageError> {
    if raw.is_empty() {
        return Err(syntax(line, "empty key before `:`"));
    }
    if raw.starts_with('"') || raw.starts_with('\'') {
        match scalar(raw, line)? {
            Node::Str(s) => Ok(s),
            _ => Err(syntax(line, "bad quoted key")),
        }
    } else {
        Ok(raw.to_string())
    }
}

/// A YAML scalar: quoted string, number, `.Inf`/`.Nan`, or plain string.
fn scalar(text: &str, line: usize) -> Result<Node, StorageError> {
    if let Some(body) = text.strip_prefix('"') {
        let mut out = String::new();
        let mut chars = body.chars();
        loop {
            match chars.next() {
                None => return Err(syntax(line, "unterminated `\"` string")),
                Some('"') => break,
                Some('\\') => match chars.next() {
                    Some('n') => out.push('\n'),
                    Some('t') => out.push('\t'),
                    Some('r') => out.push('\r'),
                    Some('0') => out.push('\0'),
                    Some(c @ ('"' | '\\' | '/' | '\'')) => out.push(c),
                    Some(c) => return Err(syntax(line, format!("unknown escape `\\{c}` in a string"))),
                    None => return Err(syntax(line, "unterminated `\"` string")),
                },
                Some(c) => out.push(c),
            }
        }
        if !chars.as_str().trim().is_empty() {
            return Err(syntax(line, format!("text after a closing quote: `{}`", clip(chars.as_str()))));
        }
        return Ok(Node::Str(out));
    }
    if let Some(body) = text.strip_prefix('\'') {
        let mut out = String::new();
        let mut chars = body.chars().peekable();
        loop {
            match chars.next() {
                None => return Err(syntax(line, "unterminated `'` string")),
                Some('\'') => {
                    if chars.peek() == Some(&'\'') {
                        chars.next();
                        out.push('\'');
                    } else {
                        break;
                    }
                }
                Some(c) => out.push(c),
            }
        }
        let rest: String = chars.collect();
        if !rest.trim().is_empty() {
            return Err(syntax(line, format!("text after a closing quote: `{}`", clip(&rest))));
        }
        return Ok(Node::Str(out));
    }
    Ok(plain_scalar(text))
}

/// A number if `text` is one (OpenCV's forms, including `1.`, `.5`, `.Inf`, `-.Inf`, `.Nan`), else a
/// string.
fn plain_scalar(text: &str) -> Node {
    match text {
        ".Inf" | ".inf" | ".INF" | "+.Inf" | "+.inf" => return Node::Real(f64::INFINITY),
        "-.Inf" | "-.inf" | "-.INF" => return Node::Real(f64::NEG_INFINITY),
        ".Nan" | ".nan" | ".NaN" | ".NAN" => return Node::Real(f64::NAN),
        _ => {}
    }
    let numeric = !text.is_empty()
        && text.chars().all(|c| c.is_ascii_digit() || matches!(c, '+' | '-' | '.' | 'e' | 'E'))
        && text.chars().any(|c| c.is_ascii_digit());
    if numeric {
        if let Ok(i) = text.parse::<i64>() {
            return Node::Int(i);
        }
        if let Ok(r) = text.parse::<f64>() {
            return Node::Real(r);
        }
    }
    Node::Str(text.to_string())
}

fn apply_tag(tag: Option<&str>, node: Node, line: usize) -> Result<Node, StorageError> {
    match tag {
        Some(t) if t.ends_with("opencv-matrix") || t.ends_with("opencv-matrix>") => match node {
            Node::Map(entries) => Ok(Node::Mat(to_mat(&entries, line)?)),
            _ => Err(syntax(line, "an opencv-matrix must be a map with rows, cols, dt and data")),
        },
        _ => Ok(node),
    }
}

/// Build a matrix from its `rows`, `cols`, `dt`, `data` keys.
fn to_mat(entries: &[Entry], line: usize) -> Result<Mat, StorageError> {
    let field = |k: &str| entries.iter().find(|e| e.key == k);
    let dim = |k: &str| -> Result<usize, StorageError> {
        let e = field(k).ok_or_else(|| syntax(line, format!("opencv-matrix without `{k}`")))?;
        match e.node {
            Node::Int(v) if (0..=i64::from(i32::MAX)).contains(&v) => Ok(v as usize),
            _ => Err(syntax(e.line, format!("opencv-matrix `{k}` must be a non-negative integer"))),
        }
    };
    let rows = dim("rows")?;
    let cols = dim("cols")?;
    let dt_entry = field("dt").ok_or_else(|| syntax(line, "opencv-matrix without `dt`"))?;
    let dt = match &dt_entry.node {
        Node::Str(s) => s.clone(),
        // `dt: 1` would be odd, but keep the text.
        Node::Int(i) => i.to_string(),
        _ => return Err(syntax(dt_entry.line, "opencv-matrix `dt` must be a type code such as `d`")),
    };
    let digits: String = dt.chars().take_while(char::is_ascii_digit).collect();
    let code: String = dt.chars().skip(digits.len()).collect();
    if !matches!(code.as_str(), "u" | "c" | "w" | "s" | "i" | "f" | "d" | "h") {
        return Err(syntax(
            dt_entry.line,
            format!("opencv-matrix `dt: {dt}`: unknown type code (expected d, f, i, ...)"),
        ));
    }
    let channels = if digits.is_empty() { 1 } else { digits.parse::<usize>().unwrap_or(0) };
    if channels == 0 || channels > 512 {
        return Err(syntax(dt_entry.line, format!("opencv-matrix `dt: {dt}`: bad channel count")));
    }
    let data_entry = field("data").ok_or_else(|| syntax(line, "opencv-matrix without `data`"))?;
    let mut data = Vec::new();
    for item in data_entry.node.items() {
        match item.as_f64() {
            Some(v) => data.push(v),
            None => {
                // An empty matrix is written as `data: []` (YAML) or `<data></data>` (XML).
                if matches!(item, Node::Str(s) if s.is_empty()) && data_entry.node.items().len() == 1 {
                    continue;
                }
                return Err(syntax(data_entry.line, "opencv-matrix `data` holds a value that is not a number"));
            }
        }
    }
    let expected = rows.checked_mul(cols).and_then(|n| n.checked_mul(channels));
    if expected != Some(data.len()) {
        return Err(syntax(
            data_entry.line,
            format!(
                "opencv-matrix {rows}x{cols} (dt {dt}) needs {} values, `data` has {}",
                expected.map_or_else(|| "too many".to_string(), |n| n.to_string()),
                data.len()
            ),
        ));
    }
    Ok(Mat { rows, cols, dt, data })
}

// ------------------------------------------------------------------------------------------------
// XML
// ------------------------------------------------------------------------------------------------

/// Read FileStorage XML.
pub fn read_xml(text: &str) -> Result<Storage, StorageError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut p = XmlParser { s: text, at: 0, line: 1 };
    p.skip_misc()?;
    if !p.rest().starts_with('<') {
        return Err(syntax(p.line, "expected `<opencv_storage>`"));
    }
    let (name, attrs, empty) = p.open_tag()?;
    if name != "opencv_storage" {
        return Err(syntax(p.line, format!("root element is `<{name}>`, expected `<opencv_storage>`")));
    }
    let _ = attrs;
    let node = if empty { Node::Map(Vec::new()) } else { p.content(&name, 0)? };
    p.skip_misc()?;
    if !p.rest().is_empty() {
        return Err(syntax(p.line, "text after `</opencv_storage>`"));
    }
    match node {
        Node::Map(entries) => Ok(Storage { entries }),
        Node::Str(s) if s.is_empty() => Ok(Storage::default()),
        Node::Seq(items) if items.is_empty() => Ok(Storage::default()),
        _ => Err(syntax(1, "`<opencv_storage>` must hold named elements, not bare values")),
    }
}

/// An element's name, its attributes, and whether it closed itself (`/>`).
type OpenTag = (String, Vec<(String, String)>, bool);

struct XmlParser<'a> {
    s: &'a str,
    at: usize,
    line: usize,
}

impl<'a> XmlParser<'a> {
    fn rest(&self) -> &'a str {
        self.s.get(self.at..).unwrap_or("")
    }
    fn advance(&mut self, n: usize) {
        let end = (self.at + n).min(self.s.len());
        let chunk = self.s.get(self.at..end).unwrap_or("");
        self.line += chunk.matches('\n').count();
        self.at = end;
    }
    fn skip_ws(&mut self) {
        let r = self.rest();
        let n = r.len() - r.trim_start().len();
        self.advance(n);
    }
    /// Skip blanks, comments, `<?...?>` and `<!DOCTYPE ...>`.
    fn skip_misc(&mut self) -> Result<(), StorageError> {
        loop {
            self.skip_ws();
            let r = self.rest();
            if r.starts_with("<!--") {
                self.skip_comment()?;
            } else if r.starts_with("<?") {
                let Some(end) = r.find("?>") else {
                    return Err(syntax(self.line, "unclosed `<?`"));
                };
                self.advance(end + 2);
            } else if r.starts_with("<!") {
                let Some(end) = r.find('>') else {
                    return Err(syntax(self.line, "unclosed `<!`"));
                };
                self.advance(end + 1);
            } else {
                return Ok(());
            }
        }
    }
    fn skip_comment(&mut self) -> Result<(), StorageError> {
        let Some(end) = self.rest().find("-->") else {
            return Err(syntax(self.line, "unclosed comment `<!--`"));
        };
        self.advance(end + 3);
        Ok(())
    }

    /// At `<name attr="v" ...>`: name, attributes, and whether it is `/>`.
    fn open_tag(&mut self) -> Result<OpenTag, StorageError> {
        let line = self.line;
        self.advance(1);
        let r = self.rest();
        let n = r.find(|c: char| c.is_whitespace() || c == '>' || c == '/').unwrap_or(r.len());
        let name = r[..n].to_string();
        if name.is_empty() {
            return Err(syntax(line, "`<` without an element name"));
        }
        self.advance(n);
        let mut attrs = Vec::new();
        loop {
            self.skip_ws();
            let r = self.rest();
            if r.starts_with("/>") {
                self.advance(2);
                return Ok((name, attrs, true));
            }
            if r.starts_with('>') {
                self.advance(1);
                return Ok((name, attrs, false));
            }
            if r.is_empty() {
                return Err(syntax(line, format!("unclosed tag `<{}`", clip(&name))));
            }
            let eq = r.find('=').ok_or_else(|| syntax(self.line, format!("attribute without `=` in `<{name}>`")))?;
            let aname = r[..eq].trim().to_string();
            if aname.is_empty() || aname.contains(|c: char| c.is_whitespace() || c == '>' || c == '<') {
                return Err(syntax(self.line, format!("bad attribute in `<{}>`", clip(&name))));
            }
            self.advance(eq + 1);
            self.skip_ws();
            let r = self.rest();
            let Some(q) = r.chars().next().filter(|&c| c == '"' || c == '\'') else {
                return Err(syntax(self.line, format!("attribute `{aname}` value must be quoted")));
            };
            let Some(end) = r[1..].find(q) else {
                return Err(syntax(self.line, format!("unclosed quote in attribute `{aname}`")));
            };
            let value = decode_entities(&r[1..1 + end], self.line)?;
            self.advance(end + 2);
            attrs.push((aname, value));
        }
    }

    /// Content of element `name` up to and including its end tag.
    fn content(&mut self, name: &str, depth: usize) -> Result<Node, StorageError> {
        if depth > MAX_DEPTH {
            return Err(syntax(self.line, "nesting deeper than 64 levels"));
        }
        let start_line = self.line;
        let mut text = String::new();
        let mut text_line = 0;
        let mut children: Vec<Entry> = Vec::new();
        loop {
            let r = self.rest();
            let lt = r.find('<').unwrap_or(r.len());
            if !r[..lt].trim().is_empty() {
                if text_line == 0 {
                    let chunk = &r[..lt];
                    let lead = chunk.len() - chunk.trim_start().len();
                    text_line = self.line + chunk[..lead].matches('\n').count();
                }
                text.push_str(&r[..lt]);
                text.push(' ');
            }
            self.advance(lt);
            let r = self.rest();
            if r.is_empty() {
                return Err(syntax(start_line, format!("`<{name}>` is never closed")));
            }
            if r.starts_with("<!--") {
                self.skip_comment()?;
            } else if r.starts_with("<![CDATA[") {
                return Err(syntax(self.line, "CDATA sections are not supported"));
            } else if let Some(after) = r.strip_prefix("</") {
                let n = after.find('>').ok_or_else(|| syntax(self.line, "unclosed end tag"))?;
                let end_name = after[..n].trim();
                if end_name != name {
                    return Err(syntax(
                        self.line,
                        format!("`</{}>` closes `<{name}>` (opened on line {start_line})", clip(end_name)),
                    ));
                }
                self.advance(2 + n + 1);
                break;
            } else {
                let key_line = self.line;
                let (child, attrs, empty) = self.open_tag()?;
                let node = if empty { Node::Str(String::new()) } else { self.content(&child, depth + 1)? };
                let is_mat = attrs.iter().any(|(k, v)| k == "type_id" && v == "opencv-matrix");
                let node = if is_mat {
                    match node {
                        Node::Map(entries) => Node::Mat(to_mat(&entries, key_line)?),
                        _ => return Err(syntax(key_line, "an opencv-matrix must hold <rows>, <cols>, <dt>, <data>")),
                    }
                } else {
                    node
                };
                children.push(Entry { key: child, line: key_line, node });
            }
        }
        if !children.is_empty() {
            if !text.trim().is_empty() {
                return Err(syntax(text_line, format!("`<{name}>` mixes text and elements")));
            }
            if children.iter().all(|e| e.key == "_") {
                return Ok(Node::Seq(children.into_iter().map(|e| e.node).collect()));
            }
            for (i, e) in children.iter().enumerate() {
                if let Some(first) = children[..i].iter().find(|f| f.key == e.key) {
                    return Err(syntax(
                        e.line,
                        format!(
                            "element `<{}>` appears twice in `<{name}>` (first on line {})",
                            clip(&e.key),
                            first.line
                        ),
                    ));
                }
            }
            return Ok(Node::Map(children));
        }
        let text = decode_entities(&text, text_line.max(start_line))?;
        let mut tokens = xml_tokens(&text, text_line.max(start_line))?;
        Ok(match tokens.len() {
            0 => Node::Str(String::new()),
            1 => tokens.remove(0),
            _ => Node::Seq(tokens),
        })
    }
}

fn decode_entities(s: &str, line: usize) -> Result<String, StorageError> {
    if !s.contains('&') {
        return Ok(s.to_string());
    }
    let mut out = String::with_capacity(s.len());
    let mut rest = s;
    while let Some(i) = rest.find('&') {
        out.push_str(&rest[..i]);
        let after = &rest[i + 1..];
        let Some(semi) = after.find(';').filter(|&n| n <= 10) else {
            return Err(syntax(line, "`&` without an entity such as `&amp;`"));
        };
        let name = &after[..semi];
        let c = match name {
            "lt" => '<',
            "gt" => '>',
            "amp" => '&',
            "quot" => '"',
            "apos" => '\'',
            _ => {
                let code = if let Some(hex) = name.strip_prefix("#x").or_else(|| name.strip_prefix("#X")) {
                    u32::from_str_radix(hex, 16).ok()
                } else if let Some(dec) = name.strip_prefix('#') {
                    dec.parse::<u32>().ok()
                } else {
                    None
                };
                code.and_then(char::from_u32)
                    .ok_or_else(|| syntax(line, format!("unknown entity `&{};`", clip(name))))?
            }
        };
        out.push(c);
        rest = &after[semi + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// Whitespace-separated scalars of XML text; `"..."` strings may hold blanks.
fn xml_tokens(text: &str, line: usize) -> Result<Vec<Node>, StorageError> {
    let mut out = Vec::new();
    let mut chars = text.chars().peekable();
    while let Some(&c) = chars.peek() {
        if c.is_whitespace() {
            chars.next();
            continue;
        }
        if c == '"' {
            chars.next();
            let mut s = String::new();
            loop {
                match chars.next() {
                    None => return Err(syntax(line, "unterminated `\"` string")),
                    Some('"') => break,
                    Some('\\') => match chars.next() {
                        Some('n') => s.push('\n'),
                        Some('t') => s.push('\t'),
                        Some(e) => s.push(e),
                        None => return Err(syntax(line, "unterminated `\"` string")),
                    },
                    Some(ch) => s.push(ch),
                }
            }
            out.push(Node::Str(s));
        } else {
            let mut s = String::new();
            while let Some(&ch) = chars.peek() {
                if ch.is_whitespace() {
                    break;
                }
                s.push(ch);
                chars.next();
            }
            out.push(plain_scalar(&s));
        }
    }
    Ok(out)
}

// ------------------------------------------------------------------------------------------------
// Cameras
// ------------------------------------------------------------------------------------------------

fn missing(key: &str, source: &str, hint: &str) -> StorageError {
    StorageError::Missing { key: key.into(), source_name: source.into(), hint: hint.into() }
}

fn invalid(source: &str, e: &Entry, detail: impl Into<String>) -> StorageError {
    StorageError::Invalid { source_name: source.into(), line: e.line, key: e.key.clone(), detail: detail.into() }
}

fn entry<'s>(storage: &'s Storage, keys: &[&str], source: &str, hint: &str) -> Result<&'s Entry, StorageError> {
    keys.iter().find_map(|k| storage.get(k)).ok_or_else(|| missing(keys.first().copied().unwrap_or(""), source, hint))
}

fn mat_of<'s>(e: &'s Entry, source: &str) -> Result<&'s Mat, StorageError> {
    match &e.node {
        Node::Mat(m) => {
            if m.data.iter().any(|v| !v.is_finite()) {
                return Err(invalid(source, e, "holds a value that is not finite"));
            }
            Ok(m)
        }
        _ => Err(invalid(source, e, "is not an opencv-matrix")),
    }
}

fn intrinsics_of(e: &Entry, source: &str) -> Result<Intrinsics, StorageError> {
    let m = mat_of(e, source)?;
    if m.rows != 3 || m.cols != 3 || m.data.len() != 9 {
        return Err(invalid(
            source,
            e,
            format!("must be a 3x3 single-channel matrix, is {}x{} ({})", m.rows, m.cols, m.dt),
        ));
    }
    let d = &m.data;
    // The structural zeros and the one are written exactly by every calibration tool.
    #[allow(clippy::float_cmp)]
    let not_pinhole = d[3] != 0.0 || d[6] != 0.0 || d[7] != 0.0 || d[8] != 1.0;
    if not_pinhole {
        return Err(invalid(source, e, "must be [fx s cx; 0 fy cy; 0 0 1]"));
    }
    if !(d[0] > 0.0 && d[4] > 0.0) {
        return Err(invalid(source, e, "focal lengths must be positive"));
    }
    Ok(Intrinsics { fx: d[0], fy: d[4], cx: d[2], cy: d[5], skew: d[1] })
}

fn distortion_of(e: &Entry, source: &str) -> Result<Distortion, StorageError> {
    let m = mat_of(e, source)?;
    let n = m.data.len();
    if !(m.rows == 1 || m.cols == 1 || n == 0) || !matches!(n, 0 | 4 | 5 | 8 | 12 | 14) {
        return Err(invalid(
            source,
            e,
            format!("must be a vector of 4, 5, 8, 12 or 14 coefficients, is {}x{}", m.rows, m.cols),
        ));
    }
    if m.data.iter().skip(5).any(|&v| v != 0.0) {
        return Err(invalid(
            source,
            e,
            "coefficients beyond k3 (rational, thin-prism or tilt model) are not zero; mocapd uses OpenCV's \
             5-coefficient model: calibrate without CALIB_RATIONAL_MODEL / THIN_PRISM / TILTED",
        ));
    }
    let c = |i: usize| m.data.get(i).copied().unwrap_or(0.0);
    Ok(Distortion { k1: c(0), k2: c(1), p1: c(2), p2: c(3), k3: c(4) })
}

fn rotation_of(e: &Entry, source: &str) -> Result<UnitQuaternion<f64>, StorageError> {
    let m = mat_of(e, source)?;
    if m.data.len() == 3 && (m.rows == 1 || m.cols == 1) {
        let w = Vector3::new(m.data[0], m.data[1], m.data[2]);
        let q = UnitQuaternion::from_scaled_axis(w);
        if !q.coords.iter().all(|v| v.is_finite()) {
            return Err(invalid(source, e, "rotation vector too large to be a rotation"));
        }
        return Ok(q);
    }
    if m.rows != 3 || m.cols != 3 || m.data.len() != 9 {
        return Err(invalid(source, e, "must be a 3x3 rotation matrix or a 3-element rotation vector"));
    }
    let r = Matrix3::from_row_slice(&m.data);
    let err = (r.transpose() * r - Matrix3::identity()).norm();
    if err > 1e-6 || r.determinant() <= 0.0 {
        return Err(invalid(
            source,
            e,
            format!("is not a rotation (|R^T R - I| = {err:.2e}, det = {:.6})", r.determinant()),
        ));
    }
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Ok(UnitQuaternion::from_quaternion(q.into_inner()))
}

fn translation_of(e: &Entry, source: &str) -> Result<Vector3<f64>, StorageError> {
    let m = mat_of(e, source)?;
    if m.data.len() != 3 || !(m.rows == 1 || m.cols == 1) {
        return Err(invalid(source, e, format!("must be a 3-vector, is {}x{}", m.rows, m.cols)));
    }
    Ok(Vector3::new(m.data[0], m.data[1], m.data[2]))
}

fn size_of(storage: &Storage, source: &str, size: Option<(u32, u32)>) -> Result<(u32, u32), StorageError> {
    let dim = |key: &str| -> Result<Option<u32>, StorageError> {
        match storage.get(key) {
            None => Ok(None),
            Some(e) => match e.node {
                Node::Int(v) if v > 0 && v <= i64::from(u32::MAX) => Ok(Some(v as u32)),
                _ => Err(invalid(source, e, "must be a positive integer (pixels)")),
            },
        }
    };
    match (dim("image_width")?, dim("image_height")?, size) {
        (Some(w), Some(h), _) => Ok((w, h)),
        (None, None, Some(s)) => Ok(s),
        (None, _, _) => Err(missing("image_width", source, "add image_width and image_height (pixels)")),
        (_, None, _) => Err(missing("image_height", source, "add image_width and image_height (pixels)")),
    }
}

fn name_of(storage: &Storage, key: &str, default: &str) -> String {
    // Control characters become blanks, so that every name we hold can be written and read back.
    storage
        .get(key)
        .and_then(|e| e.node.as_str())
        .map_or_else(|| default.to_string(), |s| s.chars().map(|c| if c.is_control() { ' ' } else { c }).collect())
}

/// The single camera of a storage (`camera_matrix`, `distortion_coefficients`, `image_width`,
/// `image_height`, optional `R`/`T` pose and `camera_name`). `source` names the text in errors (the
/// file name); `size` is used when the file has no image size. The name defaults to `cam0`.
pub fn camera_from_storage(
    storage: &Storage,
    source: &str,
    size: Option<(u32, u32)>,
) -> Result<CameraModel, StorageError> {
    let k = entry(storage, &["camera_matrix"], source, "a camera file holds camera_matrix (3x3) and distortion_coefficients, as written by cv::calibrateCamera's samples")?;
    let intrinsics = intrinsics_of(k, source)?;
    let d = entry(
        storage,
        &["distortion_coefficients"],
        source,
        "add distortion_coefficients (1x5: k1 k2 p1 p2 k3; zeros for none)",
    )?;
    let distortion = distortion_of(d, source)?;
    let (width, height) = size_of(storage, source, size)?;
    let rotation = match storage.get("R") {
        Some(e) => rotation_of(e, source)?,
        None => UnitQuaternion::identity(),
    };
    let t = match storage.get("T") {
        Some(e) => translation_of(e, source)?,
        None => Vector3::zeros(),
    };
    Ok(CameraModel {
        name: name_of(storage, "camera_name", "cam0"),
        width,
        height,
        intrinsics,
        distortion,
        camera_from_world: CameraFromWorld(Isometry3::from_parts(Translation3::from(t), rotation)),
    })
}

/// The stereo pair of a storage (`M1`, `D1`, `M2`, `D2`, `R`, `T`; image size from `image_width` and
/// `image_height`, else `size`). Names from `camera_name_1`/`camera_name_2`, default `cam0`/`cam1`.
pub fn stereo_from_storage(
    storage: &Storage,
    source: &str,
    size: Option<(u32, u32)>,
) -> Result<StereoPair, StorageError> {
    let hint = "a stereo file holds M1, D1, M2, D2 (intrinsics) and R, T (second camera from first), as cv::stereoCalibrate's sample writes";
    let m1 = intrinsics_of(entry(storage, &["M1", "K1"], source, hint)?, source)?;
    let d1 = distortion_of(entry(storage, &["D1"], source, hint)?, source)?;
    let m2 = intrinsics_of(entry(storage, &["M2", "K2"], source, hint)?, source)?;
    let d2 = distortion_of(entry(storage, &["D2"], source, hint)?, source)?;
    let r = rotation_of(entry(storage, &["R"], source, hint)?, source)?;
    let t = translation_of(entry(storage, &["T"], source, hint)?, source)?;
    let (width, height) = size_of(storage, source, size)?;
    let left = CameraModel {
        name: name_of(storage, "camera_name_1", "cam0"),
        width,
        height,
        intrinsics: m1,
        distortion: d1,
        camera_from_world: CameraFromWorld(Isometry3::identity()),
    };
    let right = CameraModel {
        name: name_of(storage, "camera_name_2", "cam1"),
        width,
        height,
        intrinsics: m2,
        distortion: d2,
        camera_from_world: CameraFromWorld(Isometry3::from_parts(Translation3::from(t), r)),
    };
    Ok(StereoPair { left, right })
}

/// Read a single-camera file (YAML or XML); see [`camera_from_storage`].
pub fn read_camera(text: &str, source: &str) -> Result<CameraModel, StorageError> {
    camera_from_storage(&read_storage(text)?, source, None)
}

/// Read a stereo file (YAML or XML); see [`stereo_from_storage`].
pub fn read_stereo(text: &str, source: &str) -> Result<StereoPair, StorageError> {
    stereo_from_storage(&read_storage(text)?, source, None)
}

// ------------------------------------------------------------------------------------------------
// Writing
// ------------------------------------------------------------------------------------------------

/// A real with 17 significant digits in OpenCV's style (`5.3591573396163199e+02`); `.Inf`, `-.Inf`,
/// `.Nan` for the non-finite.
pub fn format_real(v: f64) -> String {
    if v.is_nan() {
        return ".Nan".into();
    }
    if v.is_infinite() {
        return if v > 0.0 { ".Inf".into() } else { "-.Inf".into() };
    }
    let s = format!("{v:.16e}");
    match s.split_once('e') {
        Some((mantissa, exp)) => {
            let (sign, digits) = match exp.strip_prefix('-') {
                Some(d) => ('-', d),
                None => ('+', exp),
            };
            format!("{mantissa}e{sign}{digits:0>2}")
        }
        None => s,
    }
}

enum Value {
    Int(i64),
    Str(String),
    Mat(usize, usize, Vec<f64>),
}

fn yaml_string(s: &str) -> String {
    let mut out = String::from("\"");
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            '\n' => out.push_str("\\n"),
            '\t' => out.push_str("\\t"),
            c if c.is_control() => out.push(' '),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

fn xml_string(s: &str) -> String {
    let mut out = String::from("\"");
    for c in s.chars() {
        match c {
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '&' => out.push_str("&amp;"),
            '"' => out.push_str("\\&quot;"),
            '\\' => out.push_str("\\\\"),
            c if c.is_control() => out.push(' '),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

fn write_entries(entries: &[(&str, Value)], format: Format) -> String {
    let mut out = String::new();
    match format {
        Format::Yaml => {
            out.push_str("%YAML:1.0\n---\n");
            for (key, value) in entries {
                match value {
                    Value::Int(i) => out.push_str(&format!("{key}: {i}\n")),
                    Value::Str(s) => out.push_str(&format!("{key}: {}\n", yaml_string(s))),
                    Value::Mat(rows, cols, data) => {
                        out.push_str(&format!(
                            "{key}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d\n   data: ["
                        ));
                        for (i, v) in data.iter().enumerate() {
                            if i > 0 {
                                out.push(',');
                                out.push_str(if i % 3 == 0 { "\n       " } else { " " });
                            } else {
                                out.push(' ');
                            }
                            out.push_str(&format_real(*v));
                        }
                        out.push_str(" ]\n");
                    }
                }
            }
        }
        Format::Xml => {
            out.push_str("<?xml version=\"1.0\"?>\n<opencv_storage>\n");
            for (key, value) in entries {
                match value {
                    Value::Int(i) => out.push_str(&format!("<{key}>{i}</{key}>\n")),
                    Value::Str(s) => out.push_str(&format!("<{key}>{}</{key}>\n", xml_string(s))),
                    Value::Mat(rows, cols, data) => {
                        out.push_str(&format!(
                            "<{key} type_id=\"opencv-matrix\">\n  <rows>{rows}</rows>\n  <cols>{cols}</cols>\n  <dt>d</dt>\n  <data>"
                        ));
                        for (i, v) in data.iter().enumerate() {
                            out.push_str(if i % 3 == 0 { "\n    " } else { " " });
                            out.push_str(&format_real(*v));
                        }
                        out.push_str(&format!("</data></{key}>\n"));
                    }
                }
            }
            out.push_str("</opencv_storage>\n");
        }
    }
    out
}

fn k_values(k: &Intrinsics) -> Vec<f64> {
    vec![k.fx, k.skew, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0]
}

fn d_values(d: &Distortion) -> Vec<f64> {
    vec![d.k1, d.k2, d.p1, d.p2, d.k3]
}

fn pose_values(pose: &Isometry3<f64>) -> (Vec<f64>, Vec<f64>) {
    let r = pose.rotation.to_rotation_matrix().into_inner();
    let t = pose.translation.vector;
    let mut rv = Vec::with_capacity(9);
    for i in 0..3 {
        for j in 0..3 {
            rv.push(r[(i, j)]);
        }
    }
    (rv, vec![t.x, t.y, t.z])
}

/// Write a single camera: `camera_name`, `image_width`, `image_height`, `camera_matrix`,
/// `distortion_coefficients` (5x1, as OpenCV writes it), `R` (3x3) and `T` (3x1), 17
/// significant digits.
pub fn write_camera(camera: &CameraModel, format: Format) -> String {
    let (r, t) = pose_values(&camera.camera_from_world.0);
    let entries = [
        ("camera_name", Value::Str(camera.name.clone())),
        ("image_width", Value::Int(i64::from(camera.width))),
        ("image_height", Value::Int(i64::from(camera.height))),
        ("camera_matrix", Value::Mat(3, 3, k_values(&camera.intrinsics))),
        ("distortion_coefficients", Value::Mat(5, 1, d_values(&camera.distortion))),
        ("R", Value::Mat(3, 3, r)),
        ("T", Value::Mat(3, 1, t)),
    ];
    write_entries(&entries, format)
}

/// Write a stereo pair as OpenCV's stereo sample names it: `M1`, `D1`, `M2`, `D2`, `R`, `T` (the right
/// camera from the left: `right_from_world * world_from_left`), plus `image_width`, `image_height`
/// (of the left camera) and the two names.
pub fn write_stereo(pair: &StereoPair, format: Format) -> String {
    let relative = pair.right.camera_from_world.0 * pair.left.camera_from_world.0.inverse();
    let (r, t) = pose_values(&relative);
    let entries = [
        ("camera_name_1", Value::Str(pair.left.name.clone())),
        ("camera_name_2", Value::Str(pair.right.name.clone())),
        ("image_width", Value::Int(i64::from(pair.left.width))),
        ("image_height", Value::Int(i64::from(pair.left.height))),
        ("M1", Value::Mat(3, 3, k_values(&pair.left.intrinsics))),
        ("D1", Value::Mat(5, 1, d_values(&pair.left.distortion))),
        ("M2", Value::Mat(3, 3, k_values(&pair.right.intrinsics))),
        ("D2", Value::Mat(5, 1, d_values(&pair.right.distortion))),
        ("R", Value::Mat(3, 3, r)),
        ("T", Value::Mat(3, 1, t)),
    ];
    write_entries(&entries, format)
}

#[cfg(test)]
// Exact comparisons are the point of these tests; the literals are the files' own digits.
#[allow(clippy::float_cmp, clippy::excessive_precision)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    const LEFT_INTRINSICS_START: &str = "%YAML:1.0\n---\nnframes: 13\nimage_width: 640\nimage_height: 480\n\
        square_size: 2.5000000372529030e-02\naspectRatio: 1.\nflags: 2\ncamera_matrix: !!opencv-matrix\n   rows: 3\n\
        \x20  cols: 3\n   dt: d\n   data: [ 5.3591573396163199e+02, 0., 3.4228315473308373e+02, 0.,\n\
        \x20      5.3591573396163199e+02, 2.3557082909788173e+02, 0., 0., 1. ]\n";

    fn camera() -> CameraModel {
        CameraModel {
            name: "cam 7 \"left\"".into(),
            width: 1280,
            height: 1024,
            intrinsics: Intrinsics { fx: 1100.123456789012, fy: 1099.75, cx: 640.1, cy: 510.9, skew: 0.25 },
            distortion: Distortion { k1: -0.08, k2: 0.02, p1: 1e-4, p2: -2e-4, k3: 1.0 / 3.0 },
            camera_from_world: CameraFromWorld::look_at(
                &Point3::new(3.0, 1.0, 2.0),
                &Point3::origin(),
                &nalgebra::Vector3::z(),
            ),
        }
    }

    fn rotation_matrix(c: &CameraModel) -> Matrix3<f64> {
        c.camera_from_world.0.rotation.to_rotation_matrix().into_inner()
    }

    /// The published OpenCV file, from the shared reference data: every number of the README.
    #[test]
    fn reads_left_intrinsics_yml() {
        let Some(dir) = crate::formats::require_reference_data() else { return };
        let path = dir.join("calib/opencv_samples_data/left_intrinsics.yml");
        let text = std::fs::read_to_string(&path).unwrap();
        let cam = read_camera(&text, "left_intrinsics.yml").unwrap();
        // The file's 17-digit values; the README's rounded ones agree to their 6 decimals.
        assert_eq!(cam.intrinsics.fx, 5.3591573396163199e+02);
        assert_eq!(cam.intrinsics.fy, 5.3591573396163199e+02);
        assert_eq!(cam.intrinsics.cx, 3.4228315473308373e+02);
        assert_eq!(cam.intrinsics.cy, 2.3557082909788173e+02);
        assert_eq!(cam.intrinsics.skew, 0.0);
        assert!((cam.intrinsics.fx - 535.915734).abs() < 5e-7 && (cam.intrinsics.cx - 342.283155).abs() < 5e-7);
        let d = cam.distortion;
        assert_eq!(
            [d.k1, d.k2, d.p1, d.p2, d.k3],
            [
                -2.6637260909660682e-01,
                -3.8588898922304653e-02,
                1.7831947042852964e-03,
                -2.8122100441115472e-04,
                2.3839153080878486e-01
            ]
        );
        assert!((d.k1 - -0.266373).abs() < 5e-7);
        assert_eq!((cam.width, cam.height), (640, 480));
        // The other keys through the generic reader.
        let s = read_storage(&text).unwrap();
        assert_eq!(s.get("nframes").unwrap().node, Node::Int(13));
        assert_eq!(s.get("aspectRatio").unwrap().node, Node::Real(1.0));
        let per_view = s.get("per_view_reprojection_errors").unwrap().node.as_mat().unwrap();
        assert_eq!((per_view.rows, per_view.cols, per_view.dt.as_str()), (13, 1, "f"));
        assert_eq!(per_view.data[1], 1.18204820e+00);
        let ext = s.get("extrinsic_parameters").unwrap().node.as_mat().unwrap();
        assert_eq!((ext.rows, ext.cols, ext.data.len()), (13, 6, 78));
        assert_eq!(ext.at(12, 5), Some(3.1243767202759759e-01));
        assert_eq!(s.get("camera_matrix").unwrap().line, 11);
    }

    /// `stereo_calib.xml` is OpenCV's image list for the stereo sample, not a calibration.
    #[test]
    fn stereo_calib_xml_is_an_image_list() {
        let Some(dir) = crate::formats::require_reference_data() else { return };
        let text = std::fs::read_to_string(dir.join("calib/opencv_samples_data/stereo_calib.xml")).unwrap();
        let e = read_camera(&text, "stereo_calib.xml").unwrap_err();
        assert!(e.to_string().starts_with("no camera_matrix in stereo_calib.xml"), "{e}");
        let e = read_stereo(&text, "stereo_calib.xml").unwrap_err();
        assert!(e.to_string().starts_with("no M1 in stereo_calib.xml"), "{e}");
        let s = read_storage(&text).unwrap();
        let list = s.get("imagelist").unwrap().node.strings().unwrap();
        assert_eq!(list.len(), 26);
        assert_eq!((list[0], list[1], list[25]), ("left01.jpg", "right01.jpg", "right14.jpg"));
        assert!(!list.contains(&"left10.jpg"), "the sample set has no pair 10");
    }

    #[test]
    fn write_read_round_trip_is_exact() {
        let cam = camera();
        for format in [Format::Yaml, Format::Xml] {
            let text = write_camera(&cam, format);
            let back = read_camera(&text, "mem").unwrap();
            assert_eq!(back.name, cam.name);
            assert_eq!((back.width, back.height), (cam.width, cam.height));
            assert_eq!(back.intrinsics, cam.intrinsics);
            assert_eq!(back.distortion, cam.distortion);
            assert_eq!(back.camera_from_world.0.translation, cam.camera_from_world.0.translation);
            // The matrix is written exactly; matrix -> quaternion -> matrix costs a few ulps.
            assert!((rotation_matrix(&back) - rotation_matrix(&cam)).abs().max() < 1e-15);
        }
    }

    #[test]
    fn stereo_round_trip() {
        let left = camera();
        let mut right = camera();
        right.name = "cam1".into();
        right.intrinsics.fx = 1234.5;
        right.distortion.k1 = 0.1;
        right.camera_from_world =
            CameraFromWorld::look_at(&Point3::new(3.0, -1.0, 2.0), &Point3::origin(), &nalgebra::Vector3::z());
        let pair = StereoPair { left: left.clone(), right: right.clone() };
        for format in [Format::Yaml, Format::Xml] {
            let back = read_stereo(&write_stereo(&pair, format), "mem").unwrap();
            assert_eq!(back.left.intrinsics, left.intrinsics);
            assert_eq!(back.right.intrinsics, right.intrinsics);
            assert_eq!(back.right.distortion, right.distortion);
            assert_eq!(back.left.camera_from_world.0, Isometry3::identity());
            // The relative pose, from composing two poses: round-off of a few 1e-16 per element.
            let rel = right.camera_from_world.0 * left.camera_from_world.0.inverse();
            let got = back.right.camera_from_world.0;
            assert!((got.translation.vector - rel.translation.vector).norm() < 1e-14);
            assert!(got.rotation.angle_to(&rel.rotation) < 1e-14);
        }
    }

    #[test]
    fn yaml_variants() {
        let text = "%YAML:1.0\n---\n# comment\nname: \"a # not a comment\"\nlist: [ 1, 2.5,\n   \"x y\", .Inf ]  # trailing\n\
                    map: { a: 1, b: [ 2, 3 ] }\nnested:\n   inner: -1.e-3\n   seq:\n      - 1\n      - two\n      - k: v\n        k2: 4\n\
                    m: !<tag:yaml.org,2002:opencv-matrix>\n   rows: 1\n   cols: 2\n   dt: f\n   data: [ 1., .5 ]\n";
        let s = read_yaml(text).unwrap();
        assert_eq!(s.get("name").unwrap().node, Node::Str("a # not a comment".into()));
        let list = s.get("list").unwrap().node.items().to_vec();
        assert_eq!(list, vec![Node::Int(1), Node::Real(2.5), Node::Str("x y".into()), Node::Real(f64::INFINITY)]);
        let map = &s.get("map").unwrap().node;
        assert_eq!(map.get("b").unwrap().node, Node::Seq(vec![Node::Int(2), Node::Int(3)]));
        let nested = &s.get("nested").unwrap().node;
        assert_eq!(nested.get("inner").unwrap().node, Node::Real(-1e-3));
        let seq = nested.get("seq").unwrap().node.items();
        assert_eq!(seq.len(), 3);
        assert_eq!(seq[2].get("k2").unwrap().node, Node::Int(4));
        let m = s.get("m").unwrap().node.as_mat().unwrap();
        assert_eq!(m.data, vec![1.0, 0.5]);
        assert!(read_yaml(LEFT_INTRINSICS_START).is_ok());
    }

    #[test]
    fn xml_variants() {
        let text = "<?xml version=\"1.0\"?>\n<!-- c -->\n<opencv_storage>\n<a>1</a>\n<s>\"x &amp; y\"</s>\n\
                    <list>1 2.5 word</list>\n<seq><_>1</_><_><k>2</k></_></seq>\n<e/>\n\
                    <m type_id=\"opencv-matrix\"><rows>1</rows><cols>1</cols><dt>d</dt><data>3.</data></m>\n</opencv_storage>\n";
        let s = read_xml(text).unwrap();
        assert_eq!(s.get("a").unwrap().node, Node::Int(1));
        assert_eq!(s.get("s").unwrap().node, Node::Str("x & y".into()));
        assert_eq!(s.get("list").unwrap().node.items().len(), 3);
        assert_eq!(s.get("seq").unwrap().node.items().len(), 2);
        assert_eq!(s.get("m").unwrap().node.as_mat().unwrap().data, vec![3.0]);
        assert_eq!(s.get("m").unwrap().line, 9);
    }

    /// Every malformed input names its line.
    #[test]
    fn errors_have_line_numbers() {
        let cases: &[(&str, &str)] = &[
            ("%YAML:1.0\n---\na: 1\nb: [ 1, 2\n", "line 4: unclosed"),
            ("%YAML:1.0\n---\na: 1\n  b: 2\n", "line 4:"),
            ("%YAML:1.0\n---\na: 1\nno colon here\n", "line 4: expected `key: value`"),
            ("%YAML:1.0\n---\na: 1\na: 2\n", "line 4: key `a` appears twice (first on line 3)"),
            ("%YAML:1.0\n---\nm: !!opencv-matrix\n   rows: 2\n   cols: 2\n   dt: d\n   data: [ 1, 2, 3 ]\n", "line 7: opencv-matrix 2x2"),
            ("%YAML:1.0\n---\nm: !!opencv-matrix\n   rows: 1\n   cols: 1\n   dt: q\n   data: [ 1 ]\n", "line 6:"),
            ("%YAML:1.0\n---\ns: \"abc\n", "line 3: unterminated"),
            ("<opencv_storage>\n<a>1</b>\n</opencv_storage>", "line 2: `</b>` closes `<a>`"),
            ("<opencv_storage>\n<a>1\n", "line 2: `<a>` is never closed"),
            ("<opencv_storage>\n<m type_id=\"opencv-matrix\">\n<rows>1</rows><cols>1</cols><dt>d</dt>\n<data>x</data></m>\n</opencv_storage>", "line 4:"),
            ("<other/>", "line 1: root element"),
        ];
        for (text, want) in cases {
            let e = read_storage(text).unwrap_err().to_string();
            assert!(e.contains(want), "{text:?}: got `{e}`, want `{want}`");
        }
    }

    #[test]
    fn camera_key_errors() {
        let base = "%YAML:1.0\n---\nimage_width: 10\nimage_height: 10\n";
        let e = read_camera(
            &format!("{base}camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 1\n   dt: d\n   data: [ 1, 2, 3 ]\n"),
            "f.yml",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("f.yml: line 5: key `camera_matrix`: must be a 3x3"), "{e}");
        let k = "camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 1, 0, 2, 0, 1, 2, 0, 0, 1 ]\n";
        let e = read_camera(&format!("{base}{k}"), "f.yml").unwrap_err().to_string();
        assert!(e.starts_with("no distortion_coefficients in f.yml"), "{e}");
        let d8 = "distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 8\n   dt: d\n   data: [ 0, 0, 0, 0, 0, 0.1, 0, 0 ]\n";
        let e = read_camera(&format!("{base}{k}{d8}"), "f.yml").unwrap_err().to_string();
        assert!(e.contains("CALIB_RATIONAL_MODEL"), "{e}");
        let d4 =
            "distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 4\n   dt: d\n   data: [ 0.1, 0, 0, 0 ]\n";
        let cam = read_camera(&format!("{base}{k}{d4}"), "f.yml").unwrap();
        assert_eq!(cam.distortion.k1, 0.1);
        let e = read_camera(&format!("%YAML:1.0\n---\n{k}{d4}"), "f.yml").unwrap_err().to_string();
        assert!(e.starts_with("no image_width in f.yml"), "{e}");
    }

    /// Seeded random mutations (byte replacements, insertions of syntax characters, deletions, line
    /// duplications) of written files and the sample layout: never a panic, and any camera found still
    /// writes and reads back exactly. 3000 mutants per seed file, enough to visit every syntax branch.
    #[test]
    fn random_mutations_never_panic() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let cam = camera();
        let seeds =
            [write_camera(&cam, Format::Yaml), write_camera(&cam, Format::Xml), LEFT_INTRINSICS_START.to_string()];
        let alphabet: &[u8] = b"[]{}<>/:,-!#\"' \n\t&;.e0123456789_abcdrows";
        for seed in &seeds {
            for _ in 0..3000 {
                let mut bytes = seed.as_bytes().to_vec();
                for _ in 0..rng.gen_range(1..6) {
                    let at = rng.gen_range(0..bytes.len());
                    match rng.gen_range(0..4) {
                        0 => bytes[at] = alphabet[rng.gen_range(0..alphabet.len())],
                        1 => bytes.insert(at, alphabet[rng.gen_range(0..alphabet.len())]),
                        2 => {
                            bytes.remove(at);
                        }
                        _ => {
                            let end = (at + rng.gen_range(1..40)).min(bytes.len());
                            let chunk = bytes[at..end].to_vec();
                            bytes.splice(at..at, chunk);
                        }
                    }
                    if bytes.is_empty() {
                        bytes.push(b'a');
                    }
                }
                let text = String::from_utf8_lossy(&bytes);
                let Ok(storage) = read_storage(&text) else { continue };
                let Ok(c) = camera_from_storage(&storage, "m", Some((1, 1))) else { continue };
                for format in [Format::Yaml, Format::Xml] {
                    let back = read_camera(&write_camera(&c, format), "w").unwrap();
                    assert_eq!((back.intrinsics, back.distortion, &back.name), (c.intrinsics, c.distortion, &c.name));
                }
            }
        }
    }

    /// Malformed variations of real layouts never panic (a cheap stand-in for the fuzz targets).
    #[test]
    fn truncations_never_panic() {
        let cam = camera();
        for text in
            [write_camera(&cam, Format::Yaml), write_camera(&cam, Format::Xml), LEFT_INTRINSICS_START.to_string()]
        {
            for cut in 0..text.len() {
                if text.is_char_boundary(cut) {
                    let _ = read_storage(&text[..cut]);
                    let _ = read_camera(&text[..cut], "cut");
                }
            }
        }
        let deep = "[".repeat(10_000);
        assert!(read_yaml(&format!("a: {deep}")).is_err());
        let deep_xml = "<opencv_storage>".to_string() + &"<a>".repeat(10_000);
        assert!(read_xml(&deep_xml).is_err());
    }
}
