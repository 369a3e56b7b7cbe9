//! aniposelib's file formats: its calibration TOML and the `.npz` point files of its tests.
//!
//! Calibration TOML (written by aniposelib's `CameraGroup.dump`): one table per camera,
//!
//! ```toml
//! [cam_0]
//! name = "10"
//! size = [ 640, 512,]                      # width, height in pixels
//! matrix = [ [ 527.2, 0.0, 316.4,], [ 0.0, 525.9, 252.6,], [ 0.0, 0.0, 1.0,],]
//! distortions = [ -0.34, 0.18, 0.0, 0.0, -0.05,]   # OpenCV k1, k2, p1, p2, k3
//! rotation = [ 0.06, -0.05, -0.20,]        # Rodrigues vector of camera_from_world (OpenCV rvec)
//! translation = [ 0.19, -0.004, 0.09,]     # camera_from_world translation (OpenCV tvec)
//!
//! [metadata]
//! adjusted = true
//! ```
//!
//! Tables other than `cam_N` (such as `[metadata]`) and unknown keys inside a camera table are
//! ignored. Cameras are returned in the order of `N`.
//!
//! `.npz` files are zip archives of `.npy` arrays (stored or deflated entries, optionally with zip64
//! size fields as numpy writes them). [`read_npz`] parses the zip headers itself, checks every
//! offset, length and CRC-32, and inflates with `miniz_oxide`; [`parse_npy`] reads NPY v1/v2/v3
//! headers with little-endian `float64`/`float32` data in C order. [`read_points_npz`] reads
//! aniposelib's point files: `p2d.npy` of shape `(n_cams, n_points, 2)`, NaN where a camera did not
//! see the point.

use nalgebra::{Isometry3, Point2, Translation3, UnitQuaternion, Vector3};

use crate::camera::calibration::Calibration;
use crate::camera::{CameraFromWorld, CameraModel, Distortion, Intrinsics};

/// Errors reading aniposelib files.
#[derive(Debug, thiserror::Error)]
pub enum AniposeError {
    /// The calibration text is not TOML.
    #[error("aniposelib calibration: not valid TOML: {0}")]
    Toml(String),
    /// A camera table lacks a key or has a value of the wrong type or range.
    #[error("aniposelib calibration: [{table}] key `{key}`: {detail}")]
    Key {
        /// The table (`cam_3`).
        table: String,
        /// The key (`matrix`).
        key: String,
        /// What is wrong and what was expected.
        detail: String,
    },
    /// No `cam_N` table at all.
    #[error("aniposelib calibration: no [cam_N] tables; is this an aniposelib calibration file?")]
    NoCameras,
    /// The zip container is malformed.
    #[error("npz: {0}")]
    Zip(String),
    /// An `.npy` array is malformed or of an unsupported type.
    #[error("npy `{entry}`: {detail}")]
    Npy {
        /// The zip entry (`p2d.npy`), or `<bytes>` for a bare `.npy`.
        entry: String,
        /// What is wrong.
        detail: String,
    },
    /// The archive lacks an array the caller needs.
    #[error("npz: no entry `{0}` (the archive holds: {1})")]
    MissingEntry(String, String),
}

fn key_err(table: &str, key: &str, detail: impl Into<String>) -> AniposeError {
    AniposeError::Key { table: table.to_string(), key: key.to_string(), detail: detail.into() }
}

fn get_number(v: &toml::Value) -> Option<f64> {
    match v {
        toml::Value::Float(f) => Some(*f),
        toml::Value::Integer(i) => Some(*i as f64),
        _ => None,
    }
}

fn get_numbers<const N: usize>(table: &toml::Table, name: &str, key: &str) -> Result<[f64; N], AniposeError> {
    let value =
        table.get(key).ok_or_else(|| key_err(name, key, format!("missing; expected an array of {N} numbers")))?;
    let arr = value.as_array().ok_or_else(|| key_err(name, key, format!("expected an array of {N} numbers")))?;
    if arr.len() != N {
        return Err(key_err(name, key, format!("has {} elements, expected {N}", arr.len())));
    }
    let mut out = [0.0; N];
    for (i, v) in arr.iter().enumerate() {
        out[i] = get_number(v).ok_or_else(|| key_err(name, key, format!("element {i} is not a number")))?;
        if !out[i].is_finite() {
            return Err(key_err(name, key, format!("element {i} is not finite")));
        }
    }
    Ok(out)
}

/// Parse aniposelib's calibration TOML into a [`Calibration`] (cameras ordered by the `N` of
/// `[cam_N]`). The rotation is a Rodrigues vector of `camera_from_world`, as OpenCV's `rvec`.
pub fn parse_calibration_toml(text: &str) -> Result<Calibration, AniposeError> {
    let root: toml::Table = text.parse().map_err(|e: toml::de::Error| AniposeError::Toml(e.to_string()))?;
    let mut tables: Vec<(u64, &String, &toml::Table)> = Vec::new();
    for (name, value) in &root {
        let Some(index) = name.strip_prefix("cam_").and_then(|n| n.parse::<u64>().ok()) else { continue };
        let table = value.as_table().ok_or_else(|| key_err(name, name, "expected a table [cam_N]"))?;
        tables.push((index, name, table));
    }
    if tables.is_empty() {
        return Err(AniposeError::NoCameras);
    }
    tables.sort_by_key(|t| t.0);
    let mut cameras = Vec::with_capacity(tables.len());
    for (_, name, table) in tables {
        let cam_name = match table.get("name") {
            Some(toml::Value::String(s)) => s.clone(),
            Some(toml::Value::Integer(i)) => i.to_string(),
            Some(_) => return Err(key_err(name, "name", "expected a string")),
            None => return Err(key_err(name, "name", "missing; expected the camera's name as a string")),
        };
        let size = table
            .get("size")
            .and_then(|v| v.as_array())
            .ok_or_else(|| key_err(name, "size", "missing or not an array; expected [width, height] in pixels"))?;
        let dims: Vec<Option<u32>> =
            size.iter().map(|v| v.as_integer().and_then(|i| u32::try_from(i).ok()).filter(|&d| d > 0)).collect();
        let (width, height) = match dims.as_slice() {
            [Some(w), Some(h)] => (*w, *h),
            _ => return Err(key_err(name, "size", "expected [width, height]: two positive integers")),
        };
        let matrix = table.get("matrix").and_then(|v| v.as_array()).ok_or_else(|| {
            key_err(name, "matrix", "missing or not an array; expected the 3x3 camera matrix as 3 rows")
        })?;
        if matrix.len() != 3 {
            return Err(key_err(name, "matrix", format!("has {} rows, expected 3", matrix.len())));
        }
        let mut k = [[0.0; 3]; 3];
        for (r, row) in matrix.iter().enumerate() {
            let row = row.as_array().ok_or_else(|| key_err(name, "matrix", format!("row {r} is not an array")))?;
            if row.len() != 3 {
                return Err(key_err(name, "matrix", format!("row {r} has {} elements, expected 3", row.len())));
            }
            for (c, v) in row.iter().enumerate() {
                k[r][c] = get_number(v)
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| key_err(name, "matrix", format!("element [{r}][{c}] is not a finite number")))?;
            }
        }
        if k[1][0].abs() > 1e-12 || k[2][0].abs() > 1e-12 || k[2][1].abs() > 1e-12 || (k[2][2] - 1.0).abs() > 1e-12 {
            return Err(key_err(name, "matrix", "expected an upper-triangular camera matrix with last row [0, 0, 1]"));
        }
        if !(k[0][0] > 0.0 && k[1][1] > 0.0) {
            return Err(key_err(name, "matrix", "focal lengths (matrix[0][0], matrix[1][1]) must be positive"));
        }
        let dist = table
            .get("distortions")
            .and_then(|v| v.as_array())
            .ok_or_else(|| key_err(name, "distortions", "missing or not an array; expected [k1, k2, p1, p2, k3]"))?;
        if dist.is_empty() || dist.len() > 5 {
            return Err(key_err(name, "distortions", format!("has {} elements, expected 1 to 5", dist.len())));
        }
        let mut d = [0.0; 5];
        for (i, v) in dist.iter().enumerate() {
            d[i] = get_number(v)
                .filter(|x| x.is_finite())
                .ok_or_else(|| key_err(name, "distortions", format!("element {i} is not a finite number")))?;
        }
        let rvec = get_numbers::<3>(table, name, "rotation")?;
        let tvec = get_numbers::<3>(table, name, "translation")?;
        let rotation = UnitQuaternion::from_scaled_axis(Vector3::from(rvec));
        cameras.push(CameraModel {
            name: cam_name,
            width,
            height,
            intrinsics: Intrinsics { fx: k[0][0], fy: k[1][1], cx: k[0][2], cy: k[1][2], skew: k[0][1] },
            distortion: Distortion { k1: d[0], k2: d[1], p1: d[2], p2: d[3], k3: d[4] },
            camera_from_world: CameraFromWorld(Isometry3::from_parts(
                Translation3::from(Vector3::from(tvec)),
                rotation,
            )),
        });
    }
    Ok(Calibration { cameras })
}

/// A float as TOML: shortest round-trip digits, always with a decimal point or exponent.
fn toml_float(x: f64) -> String {
    if x.is_nan() {
        "nan".into()
    } else if x.is_infinite() {
        if x > 0.0 { "inf" } else { "-inf" }.into()
    } else {
        format!("{x:?}")
    }
}

fn toml_string(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    out.push('"');
    for ch in s.chars() {
        match ch {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if (c as u32) < 0x20 || c as u32 == 0x7f => out.push_str(&format!("\\u{:04X}", c as u32)),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

/// Write a [`Calibration`] as aniposelib's calibration TOML (`[cam_0]`, `[cam_1]`, ... in order),
/// readable by aniposelib's `CameraGroup.load` and by [`parse_calibration_toml`].
pub fn write_calibration_toml(calibration: &Calibration) -> String {
    let mut out = String::new();
    for (i, c) in calibration.cameras.iter().enumerate() {
        let k = &c.intrinsics;
        let d = &c.distortion;
        let r = c.camera_from_world.0.rotation.scaled_axis();
        let t = c.camera_from_world.0.translation.vector;
        let f = toml_float;
        out.push_str(&format!("[cam_{i}]\n"));
        out.push_str(&format!("name = {}\n", toml_string(&c.name)));
        out.push_str(&format!("size = [ {}, {},]\n", c.width, c.height));
        out.push_str(&format!(
            "matrix = [ [ {}, {}, {},], [ 0.0, {}, {},], [ 0.0, 0.0, 1.0,],]\n",
            f(k.fx),
            f(k.skew),
            f(k.cx),
            f(k.fy),
            f(k.cy)
        ));
        out.push_str(&format!("distortions = [ {}, {}, {}, {}, {},]\n", f(d.k1), f(d.k2), f(d.p1), f(d.p2), f(d.k3)));
        out.push_str(&format!("rotation = [ {}, {}, {},]\n", f(r.x), f(r.y), f(r.z)));
        out.push_str(&format!("translation = [ {}, {}, {},]\n\n", f(t.x), f(t.y), f(t.z)));
    }
    out
}

/// A numeric array from an `.npy` file, converted to `f64`, in C (row-major) order.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    /// The array's shape (empty for a scalar).
    pub shape: Vec<usize>,
    /// `shape.iter().product()` values, last index fastest.
    pub data: Vec<f64>,
}

fn npy_err(entry: &str, detail: impl Into<String>) -> AniposeError {
    AniposeError::Npy { entry: entry.to_string(), detail: detail.into() }
}

/// One token of the Python dict literal in an NPY header.
#[derive(Debug, PartialEq)]
enum Tok<'a> {
    Punct(u8),
    Str(&'a str),
    Int(u64),
    Ident(&'a str),
}

fn tokenize(header: &str) -> Option<Vec<Tok<'_>>> {
    let b = header.as_bytes();
    let mut i = 0;
    let mut toks = Vec::new();
    while i < b.len() {
        let c = b[i];
        match c {
            b' ' | b'\t' | b'\n' | b'\r' => i += 1,
            b'{' | b'}' | b'(' | b')' | b':' | b',' | b'[' | b']' => {
                toks.push(Tok::Punct(c));
                i += 1;
            }
            b'\'' | b'"' => {
                let end = b[i + 1..].iter().position(|&x| x == c)? + i + 1;
                toks.push(Tok::Str(header.get(i + 1..end)?));
                i = end + 1;
            }
            b'0'..=b'9' => {
                let start = i;
                while i < b.len() && b[i].is_ascii_digit() {
                    i += 1;
                }
                // Python 2 era headers may write `12L`.
                let n = header.get(start..i)?.parse().ok()?;
                if i < b.len() && b[i] == b'L' {
                    i += 1;
                }
                toks.push(Tok::Int(n));
            }
            c if c.is_ascii_alphabetic() || c == b'_' => {
                let start = i;
                while i < b.len() && (b[i].is_ascii_alphanumeric() || b[i] == b'_') {
                    i += 1;
                }
                toks.push(Tok::Ident(header.get(start..i)?));
            }
            _ => return None,
        }
    }
    Some(toks)
}

/// The three fields of an NPY header.
struct NpyHeader {
    descr: String,
    fortran_order: bool,
    shape: Vec<usize>,
}

fn parse_npy_header(entry: &str, header: &str) -> Result<NpyHeader, AniposeError> {
    let bad = |what: &str| npy_err(entry, format!("header is not a dict literal ({what}): {header:?}"));
    let toks = tokenize(header).ok_or_else(|| bad("unexpected character"))?;
    let mut it = toks.iter().peekable();
    if it.next() != Some(&Tok::Punct(b'{')) {
        return Err(bad("no opening brace"));
    }
    let (mut descr, mut fortran, mut shape) = (None, None, None);
    loop {
        match it.next() {
            Some(Tok::Punct(b'}')) => break,
            Some(Tok::Str(key)) => {
                if it.next() != Some(&Tok::Punct(b':')) {
                    return Err(bad("no colon after a key"));
                }
                match *key {
                    "descr" => match it.next() {
                        Some(Tok::Str(s)) => descr = Some(s.to_string()),
                        _ => {
                            return Err(npy_err(
                                entry,
                                "`descr` is not a simple type string (structured arrays are not supported)",
                            ))
                        }
                    },
                    "fortran_order" => match it.next() {
                        Some(Tok::Ident("True")) => fortran = Some(true),
                        Some(Tok::Ident("False")) => fortran = Some(false),
                        _ => return Err(bad("fortran_order is not True/False")),
                    },
                    "shape" => {
                        if it.next() != Some(&Tok::Punct(b'(')) {
                            return Err(bad("shape is not a tuple"));
                        }
                        let mut dims = Vec::new();
                        loop {
                            match it.next() {
                                Some(Tok::Punct(b')')) => break,
                                Some(Tok::Int(n)) => {
                                    dims.push(usize::try_from(*n).map_err(|_| bad("dimension too large"))?);
                                    match it.next() {
                                        Some(Tok::Punct(b',')) => {}
                                        Some(Tok::Punct(b')')) => break,
                                        _ => return Err(bad("shape tuple malformed")),
                                    }
                                }
                                _ => return Err(bad("shape tuple malformed")),
                            }
                        }
                        shape = Some(dims);
                    }
                    _ => return Err(bad("unknown key")),
                }
                match it.next() {
                    Some(Tok::Punct(b',')) => {}
                    Some(Tok::Punct(b'}')) => break,
                    _ => return Err(bad("no comma between entries")),
                }
            }
            _ => return Err(bad("expected a quoted key")),
        }
    }
    Ok(NpyHeader {
        descr: descr.ok_or_else(|| npy_err(entry, "header has no `descr`"))?,
        fortran_order: fortran.ok_or_else(|| npy_err(entry, "header has no `fortran_order`"))?,
        shape: shape.ok_or_else(|| npy_err(entry, "header has no `shape`"))?,
    })
}

/// Parse one `.npy` array (format v1, v2 or v3) of little-endian `float64` (`<f8`) or `float32`
/// (`<f4`) in C order. `entry` names the array in error messages.
pub fn parse_npy(entry: &str, bytes: &[u8]) -> Result<NpyArray, AniposeError> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(npy_err(entry, "no NPY magic (\\x93NUMPY); not an .npy array"));
    }
    let major = bytes[6];
    let (header_len, header_start): (usize, usize) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            let b = bytes.get(8..12).ok_or_else(|| npy_err(entry, "truncated before the header length"))?;
            (u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize, 12)
        }
        v => return Err(npy_err(entry, format!("NPY format version {v} is not supported (1, 2 or 3)"))),
    };
    let header_end = header_start.checked_add(header_len).filter(|&e| e <= bytes.len()).ok_or_else(|| {
        npy_err(entry, format!("header length {header_len} runs past the end ({} bytes)", bytes.len()))
    })?;
    let header = std::str::from_utf8(&bytes[header_start..header_end])
        .map_err(|_| npy_err(entry, "header is not text (UTF-8/latin-1)"))?;
    let h = parse_npy_header(entry, header)?;
    if h.fortran_order {
        return Err(npy_err(entry, "fortran_order True is not supported; save with np.ascontiguousarray"));
    }
    let item = match h.descr.as_str() {
        "<f8" => 8,
        "<f4" => 4,
        d => return Err(npy_err(entry, format!("dtype {d:?} is not supported; convert with .astype('<f8')"))),
    };
    let count = h
        .shape
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| npy_err(entry, format!("shape {:?} overflows", h.shape)))?;
    let data_bytes = &bytes[header_end..];
    if count.checked_mul(item) != Some(data_bytes.len()) {
        return Err(npy_err(
            entry,
            format!(
                "shape {:?} x {item} bytes needs {count} values but the data hold {} bytes",
                h.shape,
                data_bytes.len()
            ),
        ));
    }
    let data = if item == 8 {
        data_bytes
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect()
    } else {
        data_bytes.chunks_exact(4).map(|c| f64::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]]))).collect()
    };
    Ok(NpyArray { shape: h.shape, data })
}

fn crc32(data: &[u8]) -> u32 {
    let mut table = [0u32; 256];
    for (i, e) in table.iter_mut().enumerate() {
        let mut c = i as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
        }
        *e = c;
    }
    let mut crc = !0u32;
    for &b in data {
        crc = table[((crc ^ u32::from(b)) & 0xff) as usize] ^ (crc >> 8);
    }
    !crc
}

fn zip_err(detail: impl Into<String>) -> AniposeError {
    AniposeError::Zip(detail.into())
}

fn le16(b: &[u8], at: usize) -> Option<u16> {
    Some(u16::from_le_bytes(b.get(at..at.checked_add(2)?)?.try_into().ok()?))
}
fn le32(b: &[u8], at: usize) -> Option<u32> {
    Some(u32::from_le_bytes(b.get(at..at.checked_add(4)?)?.try_into().ok()?))
}
fn le64(b: &[u8], at: usize) -> Option<u64> {
    Some(u64::from_le_bytes(b.get(at..at.checked_add(8)?)?.try_into().ok()?))
}

/// Deflate cannot expand data by more than ~1032:1, so an entry claiming more than this many output
/// bytes per input byte is corrupt (the cap keeps allocations proportional to the file size).
const MAX_INFLATE_RATIO: usize = 1100;

/// The entries of a zip archive (`.npz`) as `(name, uncompressed bytes)`, in central-directory order.
/// Stored (method 0) and deflated (method 8) entries; zip64 sizes and offsets are understood;
/// encrypted entries, multi-disk archives and other methods are errors. CRC-32 is checked.
pub fn read_zip(bytes: &[u8]) -> Result<Vec<(String, Vec<u8>)>, AniposeError> {
    const EOCD_SIG: u32 = 0x0605_4b50;
    const EOCD_LEN: usize = 22;
    if bytes.len() < EOCD_LEN {
        return Err(zip_err(format!("{} bytes is too short for a zip archive", bytes.len())));
    }
    // The end-of-central-directory record is the last 22 bytes plus a comment of up to 65535.
    let lowest = bytes.len().saturating_sub(EOCD_LEN + 0xffff);
    let eocd = (lowest..=bytes.len() - EOCD_LEN)
        .rev()
        .find(|&i| le32(bytes, i) == Some(EOCD_SIG))
        .ok_or_else(|| zip_err("no end-of-central-directory record; not a zip/npz file or truncated"))?;
    let short = || zip_err("end-of-central-directory record truncated");
    let disk = le16(bytes, eocd + 4).ok_or_else(short)?;
    let cd_disk = le16(bytes, eocd + 6).ok_or_else(short)?;
    let mut n_entries = u64::from(le16(bytes, eocd + 10).ok_or_else(short)?);
    let mut cd_size = u64::from(le32(bytes, eocd + 12).ok_or_else(short)?);
    let mut cd_offset = u64::from(le32(bytes, eocd + 16).ok_or_else(short)?);
    if disk != 0 || cd_disk != 0 {
        return Err(zip_err("multi-disk archives are not supported"));
    }
    if n_entries == 0xffff || cd_size == 0xffff_ffff || cd_offset == 0xffff_ffff {
        // zip64: a locator (20 bytes) precedes the classic record and points at the zip64 record.
        let loc = eocd.checked_sub(20).ok_or_else(|| zip_err("zip64 locator missing"))?;
        if le32(bytes, loc) != Some(0x0706_4b50) {
            return Err(zip_err("zip64 end-of-central-directory locator missing"));
        }
        let rec = le64(bytes, loc + 8)
            .and_then(|o| usize::try_from(o).ok())
            .ok_or_else(|| zip_err("zip64 locator truncated"))?;
        if le32(bytes, rec) != Some(0x0606_4b50) {
            return Err(zip_err(format!("zip64 end-of-central-directory record not found at offset {rec}")));
        }
        let z = || zip_err("zip64 end-of-central-directory record truncated");
        n_entries = le64(bytes, rec + 32).ok_or_else(z)?;
        cd_size = le64(bytes, rec + 40).ok_or_else(z)?;
        cd_offset = le64(bytes, rec + 48).ok_or_else(z)?;
    }
    let cd_start = usize::try_from(cd_offset).map_err(|_| zip_err("central directory offset too large"))?;
    let cd_end =
        usize::try_from(cd_size).ok().and_then(|s| cd_start.checked_add(s)).filter(|&e| e <= bytes.len()).ok_or_else(
            || zip_err(format!("central directory (offset {cd_offset}, {cd_size} bytes) runs past the end")),
        )?;
    // Each central entry takes at least 46 bytes: bounds the entry count by the file size.
    if n_entries > (cd_end - cd_start) as u64 / 46 {
        return Err(zip_err(format!("{n_entries} entries cannot fit in a {cd_size}-byte central directory")));
    }
    let mut out = Vec::with_capacity(n_entries as usize);
    let mut at = cd_start;
    for index in 0..n_entries {
        let trunc = || zip_err(format!("central directory entry {index} truncated"));
        if le32(bytes, at) != Some(0x0201_4b50) || at + 46 > cd_end {
            return Err(zip_err(format!("central directory entry {index} at offset {at} has no signature")));
        }
        let flags = le16(bytes, at + 8).ok_or_else(trunc)?;
        let method = le16(bytes, at + 10).ok_or_else(trunc)?;
        let crc = le32(bytes, at + 16).ok_or_else(trunc)?;
        let mut comp_size = u64::from(le32(bytes, at + 20).ok_or_else(trunc)?);
        let mut uncomp_size = u64::from(le32(bytes, at + 24).ok_or_else(trunc)?);
        let name_len = usize::from(le16(bytes, at + 28).ok_or_else(trunc)?);
        let extra_len = usize::from(le16(bytes, at + 30).ok_or_else(trunc)?);
        let comment_len = usize::from(le16(bytes, at + 32).ok_or_else(trunc)?);
        let mut local_offset = u64::from(le32(bytes, at + 42).ok_or_else(trunc)?);
        let name_start = at + 46;
        let extra_start = name_start + name_len;
        let next = extra_start + extra_len + comment_len;
        if next > cd_end {
            return Err(trunc());
        }
        let name = String::from_utf8_lossy(&bytes[name_start..extra_start]).into_owned();
        // zip64 extended information (header id 1): present fields in the order uncompressed,
        // compressed, local offset, each only where the 32-bit field is 0xffffffff.
        let mut e = extra_start;
        while e + 4 <= extra_start + extra_len {
            let id = le16(bytes, e).ok_or_else(trunc)?;
            let len = usize::from(le16(bytes, e + 2).ok_or_else(trunc)?);
            let body = e + 4;
            if body + len > extra_start + extra_len {
                return Err(zip_err(format!("entry `{name}`: extra field runs past its end")));
            }
            if id == 1 {
                let mut p = body;
                let mut take = |field: &mut u64| -> Result<(), AniposeError> {
                    if *field == 0xffff_ffff {
                        if p + 8 > body + len {
                            return Err(zip_err(format!("entry `{name}`: zip64 extra field too short")));
                        }
                        *field = le64(bytes, p).unwrap_or(0);
                        p += 8;
                    }
                    Ok(())
                };
                take(&mut uncomp_size)?;
                take(&mut comp_size)?;
                take(&mut local_offset)?;
            }
            e = body + len;
        }
        if flags & 1 != 0 {
            return Err(zip_err(format!("entry `{name}` is encrypted")));
        }
        // Local header: 30 bytes + its own name and extra lengths, then the data.
        let local = usize::try_from(local_offset).map_err(|_| zip_err(format!("entry `{name}`: bad offset")))?;
        if le32(bytes, local) != Some(0x0403_4b50) {
            return Err(zip_err(format!("entry `{name}`: no local header at offset {local}")));
        }
        let lt = || zip_err(format!("entry `{name}`: local header truncated"));
        let lname = usize::from(le16(bytes, local + 26).ok_or_else(lt)?);
        let lextra = usize::from(le16(bytes, local + 28).ok_or_else(lt)?);
        let data_start = local + 30 + lname + lextra;
        let data_end = usize::try_from(comp_size)
            .ok()
            .and_then(|s| data_start.checked_add(s))
            .filter(|&e| e <= bytes.len())
            .ok_or_else(|| {
                zip_err(format!("entry `{name}`: {comp_size} compressed bytes run past the end of the file"))
            })?;
        let raw = &bytes[data_start..data_end];
        let uncomp = usize::try_from(uncomp_size).map_err(|_| zip_err(format!("entry `{name}`: size too large")))?;
        let data = match method {
            0 => {
                if uncomp != raw.len() {
                    return Err(zip_err(format!("stored entry `{name}`: sizes differ ({uncomp} vs {})", raw.len())));
                }
                raw.to_vec()
            }
            8 => {
                if uncomp > raw.len().saturating_mul(MAX_INFLATE_RATIO).saturating_add(1024) {
                    return Err(zip_err(format!(
                        "entry `{name}` claims {uncomp} bytes from {} compressed: impossible for deflate",
                        raw.len()
                    )));
                }
                let v = miniz_oxide::inflate::decompress_to_vec_with_limit(raw, uncomp)
                    .map_err(|e| zip_err(format!("entry `{name}`: inflate failed ({:?})", e.status)))?;
                if v.len() != uncomp {
                    return Err(zip_err(format!(
                        "entry `{name}`: inflated to {} bytes, header says {uncomp}",
                        v.len()
                    )));
                }
                v
            }
            m => {
                return Err(zip_err(format!(
                    "entry `{name}`: compression method {m} not supported (stored or deflate)"
                )))
            }
        };
        let got = crc32(&data);
        if got != crc {
            return Err(zip_err(format!("entry `{name}`: CRC-32 {got:08x} does not match the header's {crc:08x}")));
        }
        out.push((name, data));
        at = next;
    }
    Ok(out)
}

/// Every array of an `.npz` archive, as `(name without .npy, array)`.
pub fn read_npz(bytes: &[u8]) -> Result<Vec<(String, NpyArray)>, AniposeError> {
    read_zip(bytes)?
        .into_iter()
        .map(|(name, data)| {
            let array = parse_npy(&name, &data)?;
            Ok((name.strip_suffix(".npy").unwrap_or(&name).to_string(), array))
        })
        .collect()
}

/// 2D observations of points by cameras: aniposelib's `p2d` array.
#[derive(Debug, Clone, PartialEq)]
pub struct PointObservations {
    /// Number of cameras.
    pub n_cams: usize,
    /// Number of points.
    pub n_points: usize,
    /// `n_cams * n_points * 2` pixel coordinates (camera-major: `[cam][point][x, y]`), NaN where the
    /// camera did not see the point.
    pub data: Vec<f64>,
}

impl PointObservations {
    /// The pixel of `point` in `cam`, `None` when not seen (NaN or non-finite) or out of range.
    pub fn pixel(&self, cam: usize, point: usize) -> Option<Point2<f64>> {
        if cam >= self.n_cams || point >= self.n_points {
            return None;
        }
        let i = (cam * self.n_points + point) * 2;
        let (x, y) = (*self.data.get(i)?, *self.data.get(i + 1)?);
        (x.is_finite() && y.is_finite()).then(|| Point2::new(x, y))
    }

    /// Number of finite observations.
    pub fn count_seen(&self) -> usize {
        self.data.chunks_exact(2).filter(|p| p[0].is_finite() && p[1].is_finite()).count()
    }
}

/// Read aniposelib's point file: the `p2d` array of shape `(n_cams, n_points, 2)`.
pub fn read_points_npz(bytes: &[u8]) -> Result<PointObservations, AniposeError> {
    let arrays = read_npz(bytes)?;
    let names: Vec<String> = arrays.iter().map(|a| a.0.clone()).collect();
    let (_, p2d) = arrays
        .into_iter()
        .find(|(n, _)| n == "p2d")
        .ok_or_else(|| AniposeError::MissingEntry("p2d.npy".into(), names.join(", ")))?;
    match p2d.shape.as_slice() {
        [c, n, 2] => Ok(PointObservations { n_cams: *c, n_points: *n, data: p2d.data }),
        s => Err(npy_err("p2d.npy", format!("shape {s:?}, expected (n_cams, n_points, 2)"))),
    }
}

#[cfg(test)]
#[allow(clippy::float_cmp)] // values read back must be bit-exact
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    const SAMPLE: &str = r#"
[cam_1]
name = "B"
size = [ 640, 512,]
matrix = [ [ 500.0, 0.0, 320.0,], [ 0.0, 501.0, 250.0,], [ 0.0, 0.0, 1.0,],]
distortions = [ -0.3, 0.1, 0.001, -0.002, 0.0,]
rotation = [ 0.1, -0.2, 0.3,]
translation = [ 1.0, 2.0, 3.0,]
extra_key = "ignored"

[cam_0]
name = 7
size = [ 640, 512,]
matrix = [ [ 527.226, 0.0, 316.4491,], [ 0.0, 525.9586, 252.6574,], [ 0.0, 0.0, 1.0,],]
distortions = [ -0.3437, 0.1788, 0.0, 0.0, -0.0527,]
rotation = [ 0.060474844310914926, -0.04799192177943883, -0.19979243433107793,]
translation = [ 0.19647572394207602, -0.004468418573554182, 0.09406292633374266,]

[metadata]
adjusted = true
error = 0.5
"#;

    #[test]
    fn parses_cameras_in_index_order_and_ignores_metadata() {
        let cal = parse_calibration_toml(SAMPLE).unwrap();
        assert_eq!(cal.cameras.len(), 2);
        assert_eq!(cal.cameras[0].name, "7");
        assert_eq!(cal.cameras[1].name, "B");
        let c = &cal.cameras[1];
        assert_eq!((c.width, c.height), (640, 512));
        assert_eq!(c.intrinsics.fy, 501.0);
        assert_eq!(c.distortion.p2, -0.002);
        // Rodrigues (0.1, -0.2, 0.3) as OpenCV: angle = |r|, axis = r / |r|.
        let r = c.camera_from_world.0.rotation.to_rotation_matrix();
        let expect = Rotation3::new(Vector3::new(0.1, -0.2, 0.3));
        assert!((r.matrix() - expect.matrix()).norm() < 1e-15);
        assert_eq!(c.camera_from_world.0.translation.vector, Vector3::new(1.0, 2.0, 3.0));
    }

    /// Rotation vectors go through a quaternion, so the round trip is exact to a few ulps (1e-15 rad);
    /// everything else is bit-exact.
    #[test]
    fn calibration_round_trip() {
        let cal = parse_calibration_toml(SAMPLE).unwrap();
        let text = write_calibration_toml(&cal);
        let back = parse_calibration_toml(&text).unwrap();
        assert_eq!(back.cameras.len(), cal.cameras.len());
        for (a, b) in cal.cameras.iter().zip(&back.cameras) {
            assert_eq!(
                (&a.name, a.width, a.height, a.intrinsics, a.distortion),
                (&b.name, b.width, b.height, b.intrinsics, b.distortion)
            );
            assert_eq!(a.camera_from_world.0.translation, b.camera_from_world.0.translation);
            assert!(a.camera_from_world.0.rotation.angle_to(&b.camera_from_world.0.rotation) < 1e-15);
        }
    }

    #[test]
    fn errors_name_table_and_key() {
        let missing = SAMPLE.replace("translation = [ 1.0, 2.0, 3.0,]\n", "");
        let e = parse_calibration_toml(&missing).unwrap_err().to_string();
        assert!(e.contains("cam_1") && e.contains("translation") && e.contains("missing"), "{e}");
        let typed = SAMPLE.replace("size = [ 640, 512,]\nmatrix = [ [ 500.0", "size = \"640x512\"\nmatrix = [ [ 500.0");
        let e = parse_calibration_toml(&typed).unwrap_err().to_string();
        assert!(e.contains("cam_1") && e.contains("size"), "{e}");
        let short = SAMPLE.replace("rotation = [ 0.1, -0.2, 0.3,]", "rotation = [ 0.1, -0.2,]");
        let e = parse_calibration_toml(&short).unwrap_err().to_string();
        assert!(e.contains("rotation") && e.contains("expected 3"), "{e}");
        let e = parse_calibration_toml("[metadata]\na = 1\n").unwrap_err();
        assert!(matches!(e, AniposeError::NoCameras));
        assert!(matches!(parse_calibration_toml("[cam_0\n").unwrap_err(), AniposeError::Toml(_)));
    }

    fn npy_bytes(shape: &str, descr: &str, data: &[u8], version: u8) -> Vec<u8> {
        let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
        let pre = if version == 1 { 10 } else { 12 };
        while (pre + header.len() + 1) % 64 != 0 {
            header.push(' ');
        }
        header.push('\n');
        let mut out = b"\x93NUMPY".to_vec();
        out.push(version);
        out.push(0);
        if version == 1 {
            out.extend_from_slice(&(header.len() as u16).to_le_bytes());
        } else {
            out.extend_from_slice(&(header.len() as u32).to_le_bytes());
        }
        out.extend_from_slice(header.as_bytes());
        out.extend_from_slice(data);
        out
    }

    /// A minimal zip writer for the tests (stored or deflated entries, no zip64).
    fn zip_bytes(entries: &[(&str, &[u8], bool)]) -> Vec<u8> {
        let mut out = Vec::new();
        let mut central = Vec::new();
        for (name, data, deflate) in entries {
            let comp = if *deflate { miniz_oxide::deflate::compress_to_vec(data, 6) } else { data.to_vec() };
            let offset = out.len() as u32;
            let method: u16 = if *deflate { 8 } else { 0 };
            let crc = crc32(data);
            let mut common = Vec::new();
            common.extend_from_slice(&20u16.to_le_bytes());
            common.extend_from_slice(&0u16.to_le_bytes());
            common.extend_from_slice(&method.to_le_bytes());
            common.extend_from_slice(&[0; 4]);
            common.extend_from_slice(&crc.to_le_bytes());
            common.extend_from_slice(&(comp.len() as u32).to_le_bytes());
            common.extend_from_slice(&(data.len() as u32).to_le_bytes());
            common.extend_from_slice(&(name.len() as u16).to_le_bytes());
            common.extend_from_slice(&0u16.to_le_bytes());
            out.extend_from_slice(&0x0403_4b50u32.to_le_bytes());
            out.extend_from_slice(&common);
            out.extend_from_slice(name.as_bytes());
            out.extend_from_slice(&comp);
            central.extend_from_slice(&0x0201_4b50u32.to_le_bytes());
            central.extend_from_slice(&20u16.to_le_bytes());
            central.extend_from_slice(&common);
            // comment length, disk number, internal and external attributes
            central.extend_from_slice(&[0; 10]);
            central.extend_from_slice(&offset.to_le_bytes());
            central.extend_from_slice(name.as_bytes());
        }
        let cd_offset = out.len() as u32;
        out.extend_from_slice(&central);
        out.extend_from_slice(&0x0605_4b50u32.to_le_bytes());
        out.extend_from_slice(&[0; 4]);
        out.extend_from_slice(&(entries.len() as u16).to_le_bytes());
        out.extend_from_slice(&(entries.len() as u16).to_le_bytes());
        out.extend_from_slice(&(central.len() as u32).to_le_bytes());
        out.extend_from_slice(&cd_offset.to_le_bytes());
        out.extend_from_slice(&0u16.to_le_bytes());
        out
    }

    fn p2d_payload() -> Vec<u8> {
        // shape (2, 3, 2): camera 1 does not see point 1.
        let vals = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, f64::NAN, f64::NAN, 11.0, 12.5];
        vals.iter().flat_map(|v| v.to_le_bytes()).collect()
    }

    #[test]
    fn npz_stored_and_deflated_f8_f4() {
        let f8 = npy_bytes("(2, 3, 2)", "<f8", &p2d_payload(), 1);
        let f4: Vec<u8> = [1.5f32, -2.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        let f4 = npy_bytes("(2,)", "<f4", &f4, 2);
        for deflate in [false, true] {
            let zip = zip_bytes(&[("other.npy", &f4, deflate), ("p2d.npy", &f8, deflate)]);
            let all = read_npz(&zip).unwrap();
            assert_eq!(all[0].0, "other");
            assert_eq!(all[0].1, NpyArray { shape: vec![2], data: vec![1.5, -2.0] });
            let obs = read_points_npz(&zip).unwrap();
            assert_eq!((obs.n_cams, obs.n_points), (2, 3));
            assert_eq!(obs.pixel(0, 1), Some(Point2::new(3.0, 4.0)));
            assert_eq!(obs.pixel(1, 1), None);
            assert_eq!(obs.pixel(1, 2), Some(Point2::new(11.0, 12.5)));
            assert_eq!(obs.pixel(2, 0), None);
            assert_eq!(obs.count_seen(), 5);
        }
    }

    /// Every truncation and every single-byte corruption of a small archive is an error or a
    /// (CRC-checked) success, never a panic.
    #[test]
    fn malformed_npz_is_an_error_never_a_panic() {
        let f8 = npy_bytes("(2, 3, 2)", "<f8", &p2d_payload(), 1);
        for deflate in [false, true] {
            let zip = zip_bytes(&[("p2d.npy", &f8, deflate)]);
            for n in 0..zip.len() {
                assert!(read_points_npz(&zip[..n]).is_err(), "truncated to {n}");
            }
            for i in 0..zip.len() {
                for v in [0x00u8, 0xff, 0x7f] {
                    let mut z = zip.clone();
                    z[i] = v;
                    let _ = read_points_npz(&z);
                }
            }
        }
        let e = read_points_npz(&zip_bytes(&[("x.npy", &f8, false)])).unwrap_err().to_string();
        assert!(e.contains("p2d.npy") && e.contains("x"), "{e}");
        let bad = npy_bytes("(2, 3, 2)", "<i8", &p2d_payload(), 1);
        let e = read_points_npz(&zip_bytes(&[("p2d.npy", &bad, false)])).unwrap_err().to_string();
        assert!(e.contains("<i8"), "{e}");
        let short = npy_bytes("(2, 3, 3)", "<f8", &p2d_payload(), 1);
        assert!(read_points_npz(&zip_bytes(&[("p2d.npy", &short, false)])).is_err());
        let mut fortran = f8.clone();
        let at = f8.windows(5).position(|w| w == b"False").unwrap();
        fortran[at..at + 5].copy_from_slice(b"True ");
        let e = parse_npy("p", &fortran).unwrap_err().to_string();
        assert!(e.contains("fortran_order"), "{e}");
    }

    /// The real aniposelib file: 12 cameras x 176,868 points (README), every point seen twice or more.
    #[test]
    fn reads_real_aniposelib_files() {
        let Some(dir) = crate::formats::require_reference_data() else { return };
        let dir = dir.join("calib/aniposelib_mouse-outdoor_12cam");
        let text = std::fs::read_to_string(dir.join("calibration_right_4_10_2026_adjusted.toml")).unwrap();
        let cal = parse_calibration_toml(&text).unwrap();
        assert_eq!(cal.cameras.len(), 12);
        assert_eq!(cal.cameras[0].name, "10");
        assert_eq!((cal.cameras[0].width, cal.cameras[0].height), (640, 512));
        assert_eq!(cal.cameras[0].intrinsics.fx, 527.226);
        assert_eq!(cal.cameras[0].distortion.k3, -0.0527);
        let bytes = std::fs::read(dir.join("points_right_4_10_2026_sub.npz")).unwrap();
        let obs = read_points_npz(&bytes).unwrap();
        assert_eq!((obs.n_cams, obs.n_points), (12, 176_868));
        for p in 0..obs.n_points {
            let seen = (0..obs.n_cams).filter(|&c| obs.pixel(c, p).is_some()).count();
            assert!(seen >= 2, "point {p} seen by {seen}");
        }
    }
}
