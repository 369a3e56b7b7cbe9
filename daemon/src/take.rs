//! Takes on disk: `<takes-dir>/<session>/<take>/`.
//!
//! | file | what |
//! |---|---|
//! | `raw.mcap` | every sample as acquired, one MCAP channel per device (`/devices/<name>`), and the reconstructed 3D frames (`/reconstruction/frames`: tracked points, and the marker rigid bodies when `[[rigid-body]]` tables are configured); CBOR messages, log time = host time (CLOCK_MONOTONIC ns) |
//! | `calibration.toml` | the stage calibration the take was reconstructed with |
//! | `take.json` | metadata: devices, config, software version, wall-clock and monotonic start, sim seed; rewritten with the totals when the take closes (`"complete": true`) |
//!
//! The MCAP file is written append-only in small uncompressed chunks, each closed (with its CRC and
//! message index) and written out at least every `flush-interval-ms`; a daemon killed mid-take loses at
//! most that interval, and [`TakeContents::read`] reads a truncated file up to its last whole chunk.

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use mocap_drivers::{DeviceInfo, HostTime, Sample};
use mocap_engine::camera::calibration::Calibration;
use serde::{Deserialize, Serialize};

/// Name of the raw stream file in a take folder.
pub const RAW_FILE: &str = "raw.mcap";
/// Name of the metadata file.
pub const META_FILE: &str = "take.json";
/// Name of the calibration file.
pub const CALIBRATION_FILE: &str = "calibration.toml";
/// Topic of the reconstructed frames.
pub const FRAMES_TOPIC: &str = "/reconstruction/frames";
/// Topic prefix of device channels.
pub const DEVICE_TOPIC_PREFIX: &str = "/devices/";

/// One reconstructed, tracked 3D point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackedPoint {
    /// Persistent track id.
    pub track: u32,
    /// World position, metres.
    pub position_m: [f64; 3],
    /// RMS reprojection error over contributing cameras, pixels.
    pub residual_px: f64,
    /// RMS distance of the point from its rays, metres.
    pub residual_m: f64,
    /// Bit c set = camera slot c contributed.
    pub camera_mask: u64,
    /// Number of contributing cameras.
    pub cameras: u32,
}

/// One reconstructed frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame3D {
    /// Genlock tick.
    pub tick: u64,
    /// Host time of the frame (median camera stamp).
    pub host_time: HostTime,
    /// The points.
    pub points: Vec<TrackedPoint>,
    /// Cameras missing from this frame set.
    pub cameras_missing: u32,
    /// Cameras out of sync in this frame set.
    pub out_of_sync: u32,
    /// The marker rigid bodies (`[[rigid-body]]`), one per body in configuration order, solved or not.
    /// Absent from frames of takes recorded without bodies (and from takes older than the field):
    /// such frames read back with none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rigid_bodies: Vec<RigidBodyRecord>,
    /// Labels of tracks decoded from active markers' codes (`[active-markers]`), in point order; absent
    /// (read back empty) without active markers.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub labels: Vec<TrackLabel>,
}

/// A track labelled from its active marker's code.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TrackLabel {
    /// The track (a [`TrackedPoint::track`] of the frame).
    pub track: u32,
    /// The decoded code id.
    pub id: u32,
    /// The marker's name (`[active-markers] names`).
    pub name: String,
}

/// One marker rigid body in one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RigidBodyRecord {
    /// The body's name (`[[rigid-body]] name`).
    pub name: String,
    /// `world_from_body` translation, m (the last solved one when not tracked).
    pub position_m: [f64; 3],
    /// `world_from_body` rotation, unit quaternion w, x, y, z.
    pub orientation_wxyz: [f64; 4],
    /// RMS distance of the used markers from their points, m (0 when not tracked).
    pub residual_m: f64,
    /// Markers used.
    pub markers_used: u32,
    /// Whether the body was solved in this frame.
    pub tracked: bool,
    /// Per marker of the definition, the track id of the point it used.
    pub marker_tracks: Vec<Option<u32>>,
}

/// A device as recorded in the take.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TakeDevice {
    /// Index used in samples.
    pub index: u16,
    /// MCAP topic.
    pub topic: String,
    /// What the driver reported.
    pub info: DeviceInfo,
}

/// `take.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TakeMetadata {
    /// Always `mocapd-take`.
    pub format: String,
    /// Take format version (1).
    pub format_version: u32,
    /// Software name and version.
    pub software: String,
    /// Session folder name.
    pub session: String,
    /// Take folder name.
    pub take: String,
    /// Wall clock at the start, ns since the Unix epoch (CLOCK_REALTIME; never used to order samples).
    pub start_wall_clock_ns: i64,
    /// Wall clock at the start, RFC 3339 UTC.
    pub start_utc: String,
    /// CLOCK_MONOTONIC at the start (stage time 0), ns.
    pub start_monotonic_ns: i64,
    /// Stage kind (`sim`).
    pub stage: String,
    /// The simulator seed, when the stage is simulated.
    pub sim_seed: Option<u64>,
    /// Camera frame rate, Hz.
    pub frame_rate_hz: f64,
    /// Camera names in slot order (the calibration's order).
    pub camera_slots: Vec<String>,
    /// Every device opened.
    pub devices: Vec<TakeDevice>,
    /// The configuration in force, as TOML.
    pub config_toml: String,
    /// Whether the take was closed cleanly.
    pub complete: bool,
    /// Totals, filled when the take closes.
    pub totals: Option<TakeTotals>,
    /// Times a device was missing during the take (lost and re-opened by the supervisor).
    #[serde(default)]
    pub gaps: Vec<DeviceGap>,
    /// Why recording ended early (disk full, write error), if it did.
    #[serde(default)]
    pub error: Option<String>,
    /// Set when this take was made by `mocap reconstruct` from another take.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reconstructed_from: Option<ReconstructedFrom>,
}

/// Where a reconstructed take came from (`mocap reconstruct`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReconstructedFrom {
    /// The source take folder, as given.
    pub take: String,
    /// The calibration used: `take` (the source's own) or the file given.
    pub calibration: String,
}

/// A stretch of a take in which a device delivered nothing because it was lost.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeviceGap {
    /// Device name.
    pub device: String,
    /// Bus index of its samples.
    pub index: u16,
    /// CLOCK_MONOTONIC when it was lost, ns.
    pub from_monotonic_ns: i64,
    /// CLOCK_MONOTONIC when it was back, ns; `None` = still lost when the take ended.
    pub to_monotonic_ns: Option<i64>,
    /// Why it was lost.
    pub reason: String,
}

/// Totals written when a take closes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TakeTotals {
    /// Samples written.
    pub samples: u64,
    /// Reconstructed frames written.
    pub frames: u64,
    /// Bytes of `raw.mcap`.
    pub raw_bytes: u64,
    /// CLOCK_MONOTONIC at the end, ns.
    pub end_monotonic_ns: i64,
}

/// Errors of take files.
#[derive(Debug, thiserror::Error)]
pub enum TakeError {
    /// A folder or file could not be created or written.
    #[error("take {path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The MCAP layer failed.
    #[error("take {path}: MCAP: {detail}")]
    Mcap {
        /// The path.
        path: PathBuf,
        /// What failed.
        detail: String,
    },
    /// A file in the take is malformed.
    #[error("take {path}: {detail}")]
    Malformed {
        /// The path.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> TakeError + '_ {
    move |source| TakeError::Io { path: path.to_path_buf(), source }
}

/// Check that `root` can hold takes: create it and write and remove a probe file. Called before any
/// device is opened, so an unwritable folder is reported first.
pub fn check_takes_root(root: &Path) -> Result<(), TakeError> {
    fs::create_dir_all(root).map_err(io_err(root))?;
    let probe = root.join(format!(".mocapd-write-test-{}", std::process::id()));
    fs::write(&probe, b"probe").map_err(io_err(&probe))?;
    fs::remove_file(&probe).map_err(io_err(&probe))?;
    Ok(())
}

/// Create `<root>/<session>/take-NNNN` with the first free number.
pub fn create_take_dir(root: &Path, session: &str) -> Result<(PathBuf, String), TakeError> {
    let session_dir = root.join(session);
    fs::create_dir_all(&session_dir).map_err(io_err(&session_dir))?;
    for n in 1..100_000u32 {
        let name = format!("take-{n:04}");
        let dir = session_dir.join(&name);
        match fs::create_dir(&dir) {
            Ok(()) => return Ok((dir, name)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(TakeError::Io { path: dir, source: e }),
        }
    }
    Err(TakeError::Malformed { path: session_dir, detail: "no free take number below 100000".into() })
}

/// Create `<root>/<session>/<name>`; an existing take of that name is an error (never overwritten).
/// The caller has checked both names (`control::valid_take_name`).
pub fn create_named_take_dir(root: &Path, session: &str, name: &str) -> Result<PathBuf, TakeError> {
    let session_dir = root.join(session);
    fs::create_dir_all(&session_dir).map_err(io_err(&session_dir))?;
    let dir = session_dir.join(name);
    fs::create_dir(&dir).map_err(io_err(&dir))?;
    Ok(dir)
}

/// Write `value` as JSON to `path` atomically (temporary file, fsync, rename).
fn write_json_atomic<T: Serialize>(path: &Path, value: &T) -> Result<(), TakeError> {
    let tmp = path.with_extension("json.tmp");
    let text = serde_json::to_vec_pretty(value)
        .map_err(|e| TakeError::Malformed { path: path.to_path_buf(), detail: e.to_string() })?;
    let mut f = File::create(&tmp).map_err(io_err(&tmp))?;
    f.write_all(&text).map_err(io_err(&tmp))?;
    f.sync_all().map_err(io_err(&tmp))?;
    fs::rename(&tmp, path).map_err(io_err(path))?;
    Ok(())
}

/// Writes one take.
pub struct TakeWriter {
    dir: PathBuf,
    raw_path: PathBuf,
    mcap: mcap::Writer<BufWriter<File>>,
    device_channels: BTreeMap<u16, u16>,
    frames_channel: u16,
    meta: TakeMetadata,
    seq: u32,
    samples: u64,
    frames: u64,
    buf: Vec<u8>,
}

impl TakeWriter {
    /// Create the take's files in `dir` (which must exist): metadata, calibration, raw stream.
    pub fn create(dir: &Path, mut meta: TakeMetadata, calibration: &Calibration) -> Result<Self, TakeError> {
        let cal_path = dir.join(CALIBRATION_FILE);
        fs::write(&cal_path, calibration.to_toml()).map_err(io_err(&cal_path))?;
        meta.complete = false;
        meta.totals = None;
        write_json_atomic(&dir.join(META_FILE), &meta)?;
        let raw_path = dir.join(RAW_FILE);
        let file = File::create(&raw_path).map_err(io_err(&raw_path))?;
        let mcap_err = |e: mcap::McapError| TakeError::Mcap { path: raw_path.clone(), detail: e.to_string() };
        let mut mcap = mcap::WriteOptions::new()
            .compression(None)
            .profile("mocapd")
            .library(format!("mocapd {}", env!("CARGO_PKG_VERSION")))
            .chunk_size(Some(256 * 1024))
            .create(BufWriter::with_capacity(256 * 1024, file))
            .map_err(mcap_err)?;
        let mut device_channels = BTreeMap::new();
        for d in &meta.devices {
            let mut md = BTreeMap::new();
            md.insert("selector".to_string(), d.info.selector.to_string());
            md.insert("device_index".to_string(), d.index.to_string());
            let id = mcap.add_channel(0, &d.topic, "cbor", &md).map_err(mcap_err)?;
            device_channels.insert(d.index, id);
        }
        let frames_channel = mcap.add_channel(0, FRAMES_TOPIC, "cbor", &BTreeMap::new()).map_err(mcap_err)?;
        let mut md = BTreeMap::new();
        md.insert("take".to_string(), meta.take.clone());
        md.insert("session".to_string(), meta.session.clone());
        md.insert("software".to_string(), meta.software.clone());
        md.insert("start_monotonic_ns".to_string(), meta.start_monotonic_ns.to_string());
        md.insert("start_utc".to_string(), meta.start_utc.clone());
        mcap.write_metadata(&mcap::records::Metadata { name: "mocapd.take".into(), metadata: md }).map_err(mcap_err)?;
        mcap.flush().map_err(mcap_err)?;
        Ok(TakeWriter {
            dir: dir.to_path_buf(),
            raw_path,
            mcap,
            device_channels,
            frames_channel,
            meta,
            seq: 0,
            samples: 0,
            frames: 0,
            buf: Vec::with_capacity(4096),
        })
    }

    /// The take folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Bytes of `raw.mcap` on disk now (what the last flush wrote).
    pub fn raw_bytes_on_disk(&self) -> u64 {
        fs::metadata(&self.raw_path).map(|m| m.len()).unwrap_or(0)
    }

    /// Record a device that joined during the take (a configuration reload): its channel and its
    /// `take.json` entry.
    pub fn add_device(&mut self, device: TakeDevice) -> Result<(), TakeError> {
        if self.device_channels.contains_key(&device.index) {
            return Ok(());
        }
        let mut md = BTreeMap::new();
        md.insert("selector".to_string(), device.info.selector.to_string());
        md.insert("device_index".to_string(), device.index.to_string());
        let id = match self.mcap.add_channel(0, &device.topic, "cbor", &md) {
            Ok(id) => id,
            Err(e) => return Err(self.mcap_err(e)),
        };
        self.device_channels.insert(device.index, id);
        self.meta.devices.push(device);
        write_json_atomic(&self.dir.join(META_FILE), &self.meta)
    }

    /// A device was lost at `at` (its gap starts).
    pub fn device_lost(&mut self, device: &str, index: u16, at: HostTime, reason: &str) {
        self.meta.gaps.push(DeviceGap {
            device: device.to_string(),
            index,
            from_monotonic_ns: at.0,
            to_monotonic_ns: None,
            reason: reason.to_string(),
        });
    }

    /// A lost device is back at `at` (its gap ends).
    pub fn device_back(&mut self, index: u16, at: HostTime) {
        if let Some(g) = self.meta.gaps.iter_mut().rev().find(|g| g.index == index && g.to_monotonic_ns.is_none()) {
            g.to_monotonic_ns = Some(at.0);
        }
    }

    /// Close a take whose recording failed (`error`): finish the MCAP file if the disk still lets us,
    /// and record the error in `take.json`. What was flushed before stays readable either way (the
    /// take reader reads a file without its summary). Returns the first error of the closing itself.
    pub fn abandon(mut self, end: HostTime, error: &str) -> Result<PathBuf, TakeError> {
        let finished = self.mcap.finish().map_err(|e| self.mcap_err(e));
        self.meta.error = Some(error.to_string());
        self.meta.complete = false;
        let raw_bytes = self.raw_bytes_on_disk();
        self.meta.totals =
            Some(TakeTotals { samples: self.samples, frames: self.frames, raw_bytes, end_monotonic_ns: end.0 });
        let meta = write_json_atomic(&self.dir.join(META_FILE), &self.meta);
        finished.and(meta).map(|_| self.dir.clone())
    }

    fn mcap_err(&self, e: impl std::fmt::Display) -> TakeError {
        TakeError::Mcap { path: self.raw_path.clone(), detail: e.to_string() }
    }

    /// Encode `value` as CBOR and append it to `channel` at `time` (one reused buffer).
    fn put<T: Serialize>(&mut self, channel: u16, time: HostTime, value: &T) -> Result<(), TakeError> {
        self.buf.clear();
        if let Err(e) = ciborium::into_writer(value, &mut self.buf) {
            return Err(self.mcap_err(e));
        }
        self.seq = self.seq.wrapping_add(1);
        let t = u64::try_from(time.0).unwrap_or(0);
        let header =
            mcap::records::MessageHeader { channel_id: channel, sequence: self.seq, log_time: t, publish_time: t };
        let r = self.mcap.write_to_known_channel(&header, &self.buf);
        r.map_err(|e| self.mcap_err(e))
    }

    /// Whether the take lists the device of bus index `index` (its samples can be written).
    pub fn lists_device(&self, index: u16) -> bool {
        self.device_channels.contains_key(&index)
    }

    /// Append a raw sample.
    pub fn write_sample(&mut self, s: &Sample) -> Result<(), TakeError> {
        let Some(&ch) = self.device_channels.get(&s.device.0) else {
            return Err(TakeError::Malformed {
                path: self.raw_path.clone(),
                detail: format!("sample from device {} that the take does not list", s.device.0),
            });
        };
        self.put(ch, s.host_time, s)?;
        self.samples += 1;
        Ok(())
    }

    /// Append a reconstructed frame.
    pub fn write_frame(&mut self, f: &Frame3D) -> Result<(), TakeError> {
        self.put(self.frames_channel, f.host_time, f)?;
        self.frames += 1;
        Ok(())
    }

    /// Close the current chunk and write everything buffered to the file.
    pub fn flush(&mut self) -> Result<(), TakeError> {
        self.mcap.flush().map_err(|e| self.mcap_err(e))
    }

    /// Finish the MCAP file (summary, footer), fsync it, and mark the take complete.
    pub fn finish(mut self, end: HostTime) -> Result<PathBuf, TakeError> {
        self.mcap.finish().map_err(|e| self.mcap_err(e))?;
        let inner = self.mcap.into_inner();
        let file =
            inner.into_inner().map_err(|e| TakeError::Io { path: self.raw_path.clone(), source: e.into_error() })?;
        file.sync_all().map_err(io_err(&self.raw_path))?;
        let raw_bytes = file.metadata().map(|m| m.len()).unwrap_or(0);
        self.meta.complete = true;
        self.meta.totals =
            Some(TakeTotals { samples: self.samples, frames: self.frames, raw_bytes, end_monotonic_ns: end.0 });
        write_json_atomic(&self.dir.join(META_FILE), &self.meta)?;
        Ok(self.dir)
    }
}

/// Everything read back from a take.
#[derive(Debug, Clone)]
pub struct TakeContents {
    /// `take.json`.
    pub meta: TakeMetadata,
    /// `calibration.toml`.
    pub calibration: Calibration,
    /// Raw samples, in file order.
    pub samples: Vec<Sample>,
    /// Reconstructed frames, in file order.
    pub frames: Vec<Frame3D>,
    /// Whether `raw.mcap` ended early (the daemon stopped without closing the take) or is damaged;
    /// what was read is everything up to the last whole, intact chunk.
    pub truncated: Option<String>,
    /// Messages that could not be decoded (skipped; every other message is kept).
    pub corrupt_messages: u64,
    /// Chunks whose CRC did not match (skipped whole; the chunks around them are kept).
    pub corrupt_chunks: u64,
}

#[derive(Default)]
struct RawContents {
    samples: Vec<Sample>,
    frames: Vec<Frame3D>,
    stopped: Option<String>,
    corrupt_messages: u64,
    corrupt_chunks: u64,
}

/// Read `raw.mcap` defensively: top-level records one by one; each chunk is checked against its CRC
/// (and must be uncompressed with a matching size) before its records are parsed, so damaged bytes
/// cost their own chunk and nothing else, and never reach the record parser. Reading stops at the first
/// top-level record that cannot be read (a truncated tail), keeping everything before it.
fn read_raw(bytes: &[u8]) -> RawContents {
    use mcap::records::Record;
    let mut out = RawContents::default();
    let mut topics: BTreeMap<u16, String> = BTreeMap::new();
    let reader = match mcap::read::LinearReader::new_with_options(
        bytes,
        enumset::EnumSet::only(mcap::read::Options::IgnoreEndMagic),
    ) {
        Ok(r) => r,
        Err(e) => {
            out.stopped = Some(e.to_string());
            return out;
        }
    };
    let handle = |rec: Record<'_>, topics: &mut BTreeMap<u16, String>, out: &mut RawContents| match rec {
        Record::Channel(ch) => {
            topics.insert(ch.id, ch.topic);
        }
        Record::Message { header, data } => {
            let Some(topic) = topics.get(&header.channel_id) else {
                out.corrupt_messages += 1;
                return;
            };
            if topic == FRAMES_TOPIC {
                match ciborium::from_reader::<Frame3D, _>(&data[..]) {
                    Ok(f) => out.frames.push(f),
                    Err(_) => out.corrupt_messages += 1,
                }
            } else if topic.starts_with(DEVICE_TOPIC_PREFIX) {
                match ciborium::from_reader::<Sample, _>(&data[..]) {
                    Ok(s) => out.samples.push(s),
                    Err(_) => out.corrupt_messages += 1,
                }
            }
        }
        _ => {}
    };
    for rec in reader {
        match rec {
            Ok(Record::Chunk { header, data }) => {
                let intact = header.compression.is_empty()
                    && header.uncompressed_size == data.len() as u64
                    && (header.uncompressed_crc == 0 || crc32fast::hash(&data) == header.uncompressed_crc);
                if !intact {
                    out.corrupt_chunks += 1;
                    continue;
                }
                let Ok(chunk) = mcap::read::ChunkReader::new(header, &data) else {
                    out.corrupt_chunks += 1;
                    continue;
                };
                for r in chunk {
                    match r {
                        Ok(r) => handle(r, &mut topics, &mut out),
                        Err(_) => {
                            out.corrupt_chunks += 1;
                            break;
                        }
                    }
                }
            }
            Ok(r) => handle(r, &mut topics, &mut out),
            Err(e) => {
                out.stopped = Some(e.to_string());
                break;
            }
        }
    }
    out
}

impl TakeContents {
    /// Read only a take's `take.json`.
    pub fn read_meta(dir: &Path) -> Result<TakeMetadata, TakeError> {
        let meta_path = dir.join(META_FILE);
        let text = fs::read_to_string(&meta_path).map_err(io_err(&meta_path))?;
        serde_json::from_str(&text).map_err(|e| TakeError::Malformed {
            path: meta_path.clone(),
            detail: format!("{e} (is this a mocapd take folder?)"),
        })
    }

    /// Read a take folder.
    pub fn read(dir: &Path) -> Result<TakeContents, TakeError> {
        let meta = TakeContents::read_meta(dir)?;
        let cal_path = dir.join(CALIBRATION_FILE);
        let cal_text = fs::read_to_string(&cal_path).map_err(io_err(&cal_path))?;
        let calibration = Calibration::from_toml(&cal_text)
            .map_err(|e| TakeError::Malformed { path: cal_path.clone(), detail: e.to_string() })?;
        let raw_path = dir.join(RAW_FILE);
        let bytes = fs::read(&raw_path).map_err(io_err(&raw_path))?;
        let raw = read_raw(&bytes);
        let (samples, frames, mut truncated, corrupt_messages, corrupt_chunks) =
            (raw.samples, raw.frames, raw.stopped, raw.corrupt_messages, raw.corrupt_chunks);
        if truncated.is_none() && corrupt_chunks > 0 {
            truncated = Some(format!("{corrupt_chunks} damaged chunk(s) skipped"));
        }
        if truncated.is_none() && !meta.complete {
            truncated = Some("take.json says the take was not closed".into());
        }
        Ok(TakeContents { meta, calibration, samples, frames, truncated, corrupt_messages, corrupt_chunks })
    }
}

/// Today's date (UTC) as `YYYY-MM-DD`, and an RFC 3339 timestamp, from Unix nanoseconds.
pub fn utc_strings(unix_ns: i64) -> (String, String) {
    let secs = unix_ns.div_euclid(1_000_000_000);
    let days = secs.div_euclid(86_400);
    let sod = secs.rem_euclid(86_400);
    // Howard Hinnant's civil-from-days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    let date = format!("{y:04}-{m:02}-{d:02}");
    let ts = format!("{date}T{:02}:{:02}:{:02}Z", sod / 3600, (sod / 60) % 60, sod % 60);
    (date, ts)
}

#[cfg(test)]
// Exact float comparisons are the point: the take must give back the bits it was given.
#[allow(clippy::float_cmp)]
mod tests {
    use super::*;

    use mocap_drivers::{Centroid, CentroidFrame, DeviceClass, DeviceIndex, Payload, Selector};

    fn meta() -> TakeMetadata {
        let info = DeviceInfo {
            name: "cam0".into(),
            selector: "sim:camera:0".parse::<Selector>().unwrap(),
            class: DeviceClass::Camera,
            nominal_rate_hz: 120.0,
            has_device_clock: false,
            detail: String::new(),
        };
        TakeMetadata {
            format: "mocapd-take".into(),
            format_version: 1,
            software: "test".into(),
            session: "s".into(),
            take: "t".into(),
            start_wall_clock_ns: 0,
            start_utc: String::new(),
            start_monotonic_ns: 0,
            stage: "sim".into(),
            sim_seed: Some(1),
            frame_rate_hz: 120.0,
            camera_slots: vec!["cam0".into()],
            devices: vec![TakeDevice { index: 0, topic: "/devices/cam0".into(), info }],
            config_toml: String::new(),
            complete: false,
            totals: None,
            gaps: Vec::new(),
            error: None,
            reconstructed_from: None,
        }
    }

    fn write_take(dir: &Path, frames: u64, finish: bool) {
        let mut w = TakeWriter::create(dir, meta(), &Calibration::default()).unwrap();
        for k in 0..frames {
            let s = Sample {
                device: DeviceIndex(0),
                seq: k,
                host_time: HostTime(1_000 + k as i64 * 8_333_333),
                device_time: None,
                payload: Payload::Centroids(CentroidFrame {
                    tick: Some(k),
                    width: 1280,
                    height: 1024,
                    centroids: vec![Centroid { x: k as f64, y: 2.5, area: 12.0 }],
                }),
            };
            w.write_sample(&s).unwrap();
            let f = Frame3D {
                tick: k,
                host_time: s.host_time,
                points: vec![TrackedPoint {
                    track: 1,
                    position_m: [0.1, 0.2, k as f64],
                    residual_px: 0.2,
                    residual_m: 0.0004,
                    camera_mask: 0b1011,
                    cameras: 3,
                }],
                cameras_missing: 0,
                out_of_sync: 0,
                rigid_bodies: if k % 2 == 0 {
                    vec![RigidBodyRecord {
                        name: "tool".into(),
                        position_m: [k as f64, 0.5, 1.0],
                        orientation_wxyz: [0.5, 0.5, -0.5, 0.5],
                        residual_m: 0.0003,
                        markers_used: 4,
                        tracked: true,
                        marker_tracks: vec![Some(1), None, Some(7), Some(9), Some(3)],
                    }]
                } else {
                    Vec::new()
                },
                labels: if k % 3 == 0 { vec![TrackLabel { track: 1, id: 4, name: "LWRA".into() }] } else { Vec::new() },
            };
            w.write_frame(&f).unwrap();
            if k % 50 == 49 {
                w.flush().unwrap();
            }
        }
        if finish {
            w.finish(HostTime(0)).unwrap();
        } else {
            w.flush().unwrap();
        }
    }

    #[test]
    fn take_round_trips_and_survives_truncation() {
        let dir = tempfile::tempdir().unwrap();
        write_take(dir.path(), 500, true);
        let t = TakeContents::read(dir.path()).unwrap();
        assert!(t.meta.complete && t.truncated.is_none());
        assert_eq!(t.samples.len(), 500);
        assert_eq!(t.frames.len(), 500);
        assert_eq!(t.frames[499].points[0].position_m, [0.1, 0.2, 499.0]);
        assert_eq!(t.frames[498].rigid_bodies[0].position_m, [498.0, 0.5, 1.0]);
        assert_eq!(t.frames[498].rigid_bodies[0].marker_tracks[2], Some(7));
        assert!(t.frames[499].rigid_bodies.is_empty());
        assert_eq!(t.meta.totals.as_ref().unwrap().samples, 500);

        // Cut the file anywhere: what was flushed before the cut is read back, nothing panics.
        let raw = std::fs::read(dir.path().join(RAW_FILE)).unwrap();
        for cut in (0..raw.len()).step_by(raw.len() / 97 + 1) {
            std::fs::write(dir.path().join(RAW_FILE), &raw[..cut]).unwrap();
            if let Ok(t) = TakeContents::read(dir.path()) {
                assert!(t.frames.len() <= 500);
                for (i, f) in t.frames.iter().enumerate() {
                    assert_eq!(f.tick, i as u64, "frames come back in order, none invented");
                }
            }
        }
    }

    /// Damaged bytes anywhere in raw.mcap (seeded positions): never a panic, and every frame that is
    /// read back is one that was written.
    #[test]
    fn damaged_take_never_panics() {
        let dir = tempfile::tempdir().unwrap();
        write_take(dir.path(), 300, true);
        let raw = std::fs::read(dir.path().join(RAW_FILE)).unwrap();
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let rounds: usize = std::env::var("MOCAPD_FUZZ_ROUNDS").ok().and_then(|v| v.parse().ok()).unwrap_or(300);
        for _ in 0..rounds {
            let mut bytes = raw.clone();
            for _ in 0..4 {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                let i = (state % bytes.len() as u64) as usize;
                bytes[i] ^= (state >> 56) as u8 | 1;
            }
            std::fs::write(dir.path().join(RAW_FILE), &bytes).unwrap();
            if let Ok(t) = TakeContents::read(dir.path()) {
                for f in &t.frames {
                    assert!(f.tick < 300 && f.points[0].position_m == [0.1, 0.2, f.tick as f64], "invented frame");
                }
            }
        }
    }

    #[test]
    fn unfinished_take_reads_up_to_last_flush() {
        let dir = tempfile::tempdir().unwrap();
        write_take(dir.path(), 120, false);
        let t = TakeContents::read(dir.path()).unwrap();
        assert!(!t.meta.complete);
        assert!(t.truncated.is_some());
        assert_eq!(t.frames.len(), 120, "everything flushed is readable");
    }

    /// A frame as takes wrote it before rigid bodies (no `rigid_bodies` key) still reads, with none;
    /// and a frame without bodies is written without the key, byte for byte as before.
    #[test]
    fn frames_without_rigid_bodies_read_and_write_as_before() {
        #[derive(Serialize)]
        struct OldFrame3D {
            tick: u64,
            host_time: HostTime,
            points: Vec<TrackedPoint>,
            cameras_missing: u32,
            out_of_sync: u32,
        }
        let old =
            OldFrame3D { tick: 7, host_time: HostTime(99), points: Vec::new(), cameras_missing: 1, out_of_sync: 2 };
        let mut bytes = Vec::new();
        ciborium::into_writer(&old, &mut bytes).unwrap();
        let f: Frame3D = ciborium::from_reader(&bytes[..]).unwrap();
        assert_eq!((f.tick, f.cameras_missing, f.out_of_sync), (7, 1, 2));
        assert!(f.rigid_bodies.is_empty());
        let mut again = Vec::new();
        ciborium::into_writer(&f, &mut again).unwrap();
        assert_eq!(again, bytes);
    }

    #[test]
    fn utc_dates() {
        assert_eq!(utc_strings(0).1, "1970-01-01T00:00:00Z");
        // 2026-12-13T14:16:26Z
        assert_eq!(utc_strings(1_797_171_386 * 1_000_000_000).1, "2026-12-13T14:16:26Z");
        assert_eq!(utc_strings(951_782_400 * 1_000_000_000).0, "2000-02-29");
    }
}
