//! A VRPN tracker server: every live frame as `vrpn_Tracker Pos_Quat` reports, for any program built on
//! VRPN (`vrpn_Tracker_Remote`), over VRPN's own TCP protocol. Written from the protocol as VRPN's
//! `vrpn_Connection.{C,h}`, `vrpn_BaseClass.C`, `vrpn_Tracker.C` and `vrpn_Shared.C` implement it.
//!
//! # Devices (senders) and sensors
//!
//! A VRPN client names a device `NAME@HOST[:PORT]`; `NAME` is the *sender* it listens to.
//! - `Tracker0`: every rigid body of the stream model (the electromagnetic trackers), sensor `k` = the
//!   `k`-th entry of [`super::StreamModel::rigid_bodies`] (model order, 0-based). With the default stage
//!   that is one sensor, 0 = `tracker0`.
//! - One sender per rigid body, named after the body as the model names it (e.g. `tracker0`, so
//!   `tracker0@127.0.0.1:3883`), with that body alone as sensor 0. Names that VRPN cannot carry (empty,
//!   over 95 bytes, containing `@`, spaces or control characters) or that repeat another sender get no
//!   sender of their own (logged once at start); the body is still sensor `k` of `Tracker0`.
//! - `Markers`: the tracked markers, sensor = the marker's track id (persistent while it is tracked), the
//!   orientation the identity `(0, 0, 0, 1)`. VRPN clients keep fixed tables of 500 sensors
//!   (`vrpn_TRACKER_MAX_SENSORS`; `vrpn_print_devices` indexes its table with the sensor number
//!   unchecked), so sensors stay below 500: a track whose id is 500 or more (a long run creates new
//!   tracks) or whose id's sensor is still held gets the lowest free sensor instead, kept while it is
//!   tracked; a sensor is freed 1 s after its track was last seen. All clients see the same numbers.
//!   More than 500 markers at once: the rest are not sent (logged once). Of rigid bodies, the first 500.
//!
//! A sensor that is not tracked in a frame is not reported in it (VRPN has no "lost" flag); clients keep
//! the last report.
//!
//! # Frames, units, time
//!
//! - Position in metres, orientation as VRPN's quaternion order **x, y, z, w**. Positions are in our
//!   world frame (right-handed, Z up) for markers; electromagnetic tracker poses are in the transmitter's
//!   frame (no source-to-world alignment yet, see [`super::LiveRigidBody`]). VRPN fixes no axis
//!   convention; clients that want Y up rotate on their side (`vrpn_Tracker` room transforms).
//! - The message time (`tv_sec`, `tv_usec` of the header) is the frame's **capture time** (the median
//!   camera exposure stamp) on the **wall clock**, as VRPN clients expect from `gettimeofday`: our
//!   capture times are CLOCK_MONOTONIC, and the server measures the CLOCK_REALTIME - CLOCK_MONOTONIC
//!   offset once when it starts and adds it to every capture time. A wall-clock step during the run
//!   (NTP, manual) therefore does not move the stamps: they stay evenly spaced, and may drift from the
//!   wall clock by what NTP slews during the run. `tv_sec` is sent as an unsigned 32-bit word.
//! - Every report is sent over the client's TCP connection. VRPN would send `Pos_Quat` (a
//!   `vrpn_CONNECTION_LOW_LATENCY` message) over UDP when the client offers a UDP port; a VRPN endpoint
//!   without an outbound UDP socket sends everything over TCP, which is what we do: the offer (a
//!   `UDP_DESCRIPTION` system message) is read and ignored, and we send no UDP offer of our own.
//!
//! # Connections
//!
//! The server listens on TCP at `[stream.vrpn] address` (VRPN's port 3883) and on UDP at the same
//! address and port, like VRPN:
//! - **TCP** (`NAME@tcp://HOST:PORT`): the client connects, both sides send their 24-byte cookie.
//! - **UDP connect-back** (plain `NAME@HOST:PORT`, VRPN's default): the client listens on a TCP port and
//!   sends a datagram `"<its IP> <its TCP port>\0"` to our UDP port, again every 2 s until called; we
//!   connect to that port at the address the datagram came **from** (as VRPN does: the IP in the text is
//!   ignored, so a multi-homed client is called back on the interface it used) within 100 ms, then the
//!   cookies are exchanged as over TCP. Repeated requests for the same address within 3 s are ignored.
//!
//! Cookie: `"vrpn: ver. 07.35"`, two spaces, the log mode asked of the peer (`'0'`: none), NUL padding
//! to 24 bytes. A client whose cookie differs before the last `.` (another major version) gets our
//! cookie and a closed connection, logged and counted in `bad_requests`; a different minor version is
//! accepted with a warning, as VRPN does. A client asking us to keep VRPN log files (log mode 1-3, then
//! a `LOG_DESCRIPTION` with file names) is served without them: we never write files a client names.
//!
//! After the cookies we describe our senders and message types (system messages `SENDER_DESCRIPTION` =
//! -1 and `TYPE_DESCRIPTION` = -2, whose header `sender` field is the id described and whose payload is a
//! big-endian u32 length, including the NUL, then the name and its NUL), then send reports. What the
//! client sends is read: its own descriptions (kept, to recognise its messages), its UDP offer and log
//! request (ignored) and `vrpn_Base ping_message`, which we answer with `vrpn_Base pong_message` from
//! the same device (else VRPN clients print "No response from server" every second). Anything that
//! breaks the framing (a length below the header, a payload over 64000 bytes) disconnects the client,
//! counted in `bad_requests` and `clients_refused`; a malformed description is counted and skipped.
//!
//! Each message: a header of five big-endian 32-bit words (`len` = 24 + unpadded payload length,
//! `tv_sec`, `tv_usec`, `sender`, `type`) and a sixth, the per-connection sequence number (VRPN writes
//! it for sniffers, readers skip it as padding), then the payload padded with zeros to a multiple of 8.
//! `Pos_Quat` payload, 64 bytes: i32 sensor, i32 sensor again (padding), f64 x, y, z, f64 qx, qy, qz, qw.
//!
//! Each client has its own frame queue ([`super::StreamHub::subscribe`]); a client whose send stays
//! blocked for `[stream] client-timeout-ms` is disconnected (`clients_refused`) without holding up the
//! others, and frames it could not take meanwhile are counted in `frames_dropped`.
//!
//! # Checking with VRPN's own client
//!
//! Build VRPN (`git clone https://github.com/vrpn/vrpn && cmake -B build vrpn && cmake --build build`),
//! then, with `mocapd run --stream vrpn` (or `--stream vrpn=127.0.0.1:3883`) running:
//!
//! ```text
//! build/client_src/vrpn_print_devices Tracker0@127.0.0.1:3883         # UDP connect-back
//! build/client_src/vrpn_print_devices Tracker0@tcp://127.0.0.1:3883   # TCP only
//! build/client_src/vrpn_print_devices tracker0@tcp://127.0.0.1:3883 Markers@tcp://127.0.0.1:3883
//! ```
//!
//! It prints one `Tracker Tracker0@..., sensor 0: pos (x, y, z); quat (x, y, z, w)` block per report
//! (at the stage frame rate, 120 Hz by default) and no "No response from server" warning. A VRPN
//! other than 07.xx prints `check_vrpn_cookie: bad cookie` and mocapd logs the refused client.

use std::collections::HashMap;
use std::io::{self, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mocap_drivers::time::{monotonic_now, realtime_now_ns};
use mocap_drivers::HostTime;

use super::{FrameQueue, LiveFrame, ServerHandle, StreamContext, StreamError, StreamModel, VrpnConfig};

const SERVER: &str = "vrpn";

/// VRPN's network magic (`vrpn_MAGIC`); the minor version follows the last `.`.
pub const MAGIC: &[u8; 16] = b"vrpn: ver. 07.35";
/// Length of the cookie on the wire (`vrpn_MAGICLEN` + `vrpn_ALIGN`).
pub const COOKIE_LEN: usize = 24;
/// VRPN pads headers and payloads to multiples of this (`vrpn_ALIGN`).
pub const ALIGN: usize = 8;
/// The header: five 32-bit words padded to 8 bytes (we fill the padding with the sequence number).
pub const HEADER_LEN: usize = 24;
/// The largest payload accepted from a client (VRPN's TCP buffer, `vrpn_CONNECTION_TCP_BUFLEN`).
pub const MAX_PAYLOAD: usize = 64_000;
/// Longest sender or type name: VRPN's `cName` is 100 bytes and must hold the 4-byte length, the name
/// and its NUL.
pub const MAX_NAME_LEN: usize = 95;

/// VRPN's `vrpn_TRACKER_MAX_SENSORS`: clients keep per-sensor tables of this size (`vrpn_print_devices`
/// indexes one with the sensor number unchecked), so every sensor we send is below it.
pub const MAX_SENSORS: usize = 500;

/// System message: describes a sender (header `sender` = the id described).
pub const SENDER_DESCRIPTION: i32 = -1;
/// System message: describes a message type (header `sender` = the type id described).
pub const TYPE_DESCRIPTION: i32 = -2;
/// System message: the peer's UDP port (header `sender`) and host (payload, NUL-terminated).
pub const UDP_DESCRIPTION: i32 = -3;
/// System message: the peer asks us to keep log files.
pub const LOG_DESCRIPTION: i32 = -4;
/// System message: a disconnection (in log files).
pub const DISCONNECT_MESSAGE: i32 = -5;

/// The tracker report type.
pub const TYPE_POS_QUAT: &str = "vrpn_Tracker Pos_Quat";
/// A client asking whether the server of a device is alive.
pub const TYPE_PING: &str = "vrpn_Base ping_message";
/// The answer to a ping.
pub const TYPE_PONG: &str = "vrpn_Base pong_message";

/// Sender of all rigid bodies (sensor = index in the model).
pub const TRACKER_SENDER: &str = "Tracker0";
/// Sender of the tracked markers (sensor = track id).
pub const MARKERS_SENDER: &str = "Markers";

const TRACKER_ID: i32 = 0;
const MARKERS_ID: i32 = 1;
const POS_QUAT_ID: i32 = 0;
const PONG_ID: i32 = 1;
/// Our types, indexed by id.
const TYPES: [&str; 2] = [TYPE_POS_QUAT, TYPE_PONG];

/// How long any blocking call may last before the thread looks at `stop` again.
const POLL: Duration = Duration::from_millis(20);
/// How long a UDP connect-back may take to connect.
const CONNECT_BACK_TIMEOUT: Duration = Duration::from_millis(100);
/// Repeated connect-back requests for the same address within this are ignored (clients re-send every
/// 2 s until called back).
const LOB_REPEAT: Duration = Duration::from_secs(3);
/// Malformed connect-back requests are logged at most this often (all are counted).
const MALFORMED_LOG_EVERY: Duration = Duration::from_secs(10);

/// Our cookie: the magic, two spaces, the log mode asked of the peer (none), NUL padding.
pub fn cookie() -> [u8; COOKIE_LEN] {
    let mut c = [0u8; COOKIE_LEN];
    c[..MAGIC.len()].copy_from_slice(MAGIC);
    c[16] = b' ';
    c[17] = b' ';
    c[18] = b'0';
    c
}

/// What a peer's cookie says.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PeerCookie {
    /// Its magic (the text before the padding).
    pub text: String,
    /// The minor version differs from ours (accepted, with a warning).
    pub minor_differs: bool,
    /// The log mode it asks of us (0 = none, 1 = incoming, 2 = outgoing, 3 = both).
    pub log_mode: u8,
}

/// Why a peer's cookie is refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CookieError {
    /// Another major version, or not VRPN at all.
    #[error("cookie {0:?} is not VRPN {major}.xx (another major version, or not VRPN)", major = major_text())]
    Version(String),
    /// The log-mode byte is not 0..3.
    #[error("cookie {text:?} asks for log mode byte {byte:#04x}, not '0'..'3'")]
    LogMode {
        /// The cookie's text.
        text: String,
        /// The byte.
        byte: u8,
    },
}

/// Our major version as text (`07` of `vrpn: ver. 07.35`).
fn major_text() -> String {
    let end = MAGIC.iter().rposition(|&b| b == b'.').unwrap_or(MAGIC.len());
    let start = MAGIC[..end].iter().rposition(|&b| b == b' ').map_or(0, |p| p + 1);
    String::from_utf8_lossy(&MAGIC[start..end]).into_owned()
}

/// Check a peer's cookie as VRPN's `check_vrpn_cookie` does: everything up to and including the last
/// `.` of the peer's text must equal ours; the rest (the minor version) may differ. Then the log mode at
/// byte 18 must be `'0'..'3'`.
pub fn check_cookie(buf: &[u8; COOKIE_LEN]) -> Result<PeerCookie, CookieError> {
    let text_len = buf.iter().position(|&b| b == 0).unwrap_or(COOKIE_LEN);
    let text_bytes = &buf[..text_len];
    let text = String::from_utf8_lossy(text_bytes).into_owned();
    let major_len = text_bytes.iter().rposition(|&b| b == b'.').map_or(MAGIC.len(), |p| p + 1);
    let major_ok =
        major_len <= MAGIC.len() && text_bytes.len() >= major_len && text_bytes[..major_len] == MAGIC[..major_len];
    if !major_ok {
        return Err(CookieError::Version(text));
    }
    let minor_differs = buf[..MAGIC.len()] != MAGIC[..];
    let byte = buf[MAGIC.len() + 2];
    let log_mode = byte.wrapping_sub(b'0');
    if log_mode > 3 {
        return Err(CookieError::LogMode { text, byte });
    }
    Ok(PeerCookie { text: text.trim_end().to_string(), minor_differs, log_mode })
}

/// A message time as VRPN carries it (`struct timeval`, 32-bit words on the wire).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TimeVal {
    /// Seconds since the Unix epoch.
    pub sec: u32,
    /// Microseconds, 0..1_000_000.
    pub usec: u32,
}

/// CLOCK_MONOTONIC to wall clock, with the offset measured once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WallClock {
    offset_ns: i64,
}

impl WallClock {
    /// Measure CLOCK_REALTIME - CLOCK_MONOTONIC now: the tightest of a few monotonic-realtime-monotonic
    /// brackets, taken at its middle.
    pub fn measure() -> WallClock {
        let mut best: Option<(i64, i64)> = None;
        for _ in 0..8 {
            let a = monotonic_now().0;
            let wall = realtime_now_ns();
            let b = monotonic_now().0;
            let width = b - a;
            let offset = wall - (a + (b - a) / 2);
            if best.is_none_or(|(w, _)| width < w) {
                best = Some((width, offset));
            }
        }
        WallClock { offset_ns: best.map_or(0, |(_, o)| o) }
    }

    /// A clock with a given offset (tests).
    pub fn from_offset_ns(offset_ns: i64) -> WallClock {
        WallClock { offset_ns }
    }

    /// The wall-clock time of a CLOCK_MONOTONIC instant (microseconds truncated).
    pub fn timeval(&self, t: HostTime) -> TimeVal {
        let wall = t.0.saturating_add(self.offset_ns);
        TimeVal { sec: wall.div_euclid(1_000_000_000) as u32, usec: (wall.rem_euclid(1_000_000_000) / 1000) as u32 }
    }
}

/// Append one message: header (with `seq` in the padding word), payload, zero padding to 8 bytes.
pub fn push_message(out: &mut Vec<u8>, tv: TimeVal, sender: i32, msg_type: i32, seq: u32, payload: &[u8]) {
    let len = (HEADER_LEN + payload.len()) as u32;
    for word in [len, tv.sec, tv.usec, sender as u32, msg_type as u32, seq] {
        out.extend_from_slice(&word.to_be_bytes());
    }
    out.extend_from_slice(payload);
    out.resize(out.len() + padding(payload.len()), 0);
}

fn padding(len: usize) -> usize {
    (ALIGN - len % ALIGN) % ALIGN
}

/// The `vrpn_Tracker Pos_Quat` payload (see `vrpn_Tracker::encode_to`).
pub fn pos_quat_payload(sensor: i32, position_m: [f64; 3], quat_xyzw: [f64; 4]) -> [u8; 64] {
    let mut p = [0u8; 64];
    p[0..4].copy_from_slice(&sensor.to_be_bytes());
    p[4..8].copy_from_slice(&sensor.to_be_bytes());
    for (i, v) in position_m.iter().chain(quat_xyzw.iter()).enumerate() {
        p[8 + 8 * i..16 + 8 * i].copy_from_slice(&v.to_be_bytes());
    }
    p
}

/// The payload of a sender or type description: big-endian length including the NUL, name, NUL.
pub fn name_payload(name: &str) -> Vec<u8> {
    let mut p = Vec::with_capacity(name.len() + 5);
    p.extend_from_slice(&(name.len() as u32 + 1).to_be_bytes());
    p.extend_from_slice(name.as_bytes());
    p.push(0);
    p
}

/// Parse a description payload; `None` when malformed.
fn parse_name(payload: &[u8]) -> Option<String> {
    let len_bytes: [u8; 4] = payload.get(..4)?.try_into().ok()?;
    let len = u32::from_be_bytes(len_bytes) as usize;
    if len == 0 || len > MAX_NAME_LEN + 1 {
        return None;
    }
    let raw = payload.get(4..4 + len)?;
    let name = raw.split(|&b| b == 0).next().unwrap_or(raw);
    std::str::from_utf8(name).ok().map(str::to_string)
}

/// A message received from a peer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Incoming {
    /// Time stamp.
    pub tv: TimeVal,
    /// Sender id (the peer's numbering), or a system message's parameter.
    pub sender: i32,
    /// Type id (the peer's numbering; negative = system message).
    pub msg_type: i32,
    /// Payload without its padding.
    pub payload: Vec<u8>,
}

/// The byte stream from a peer cannot be framed any more.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FramingError {
    /// The length word is below the header size.
    #[error("message length {0} is shorter than the {h}-byte header", h = HEADER_LEN)]
    Short(u32),
    /// The payload is larger than VRPN itself accepts.
    #[error("message length {0} exceeds the {m}-byte payload limit", m = MAX_PAYLOAD)]
    TooLong(u32),
}

/// Incremental message framing of a peer's byte stream.
#[derive(Debug, Default)]
pub struct Decoder {
    buf: Vec<u8>,
    start: usize,
}

impl Decoder {
    /// Add received bytes.
    pub fn extend(&mut self, bytes: &[u8]) {
        if self.start > 0 && self.start == self.buf.len() {
            self.buf.clear();
            self.start = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// The next whole message, `None` until more bytes arrive.
    pub fn next_message(&mut self) -> Result<Option<Incoming>, FramingError> {
        let avail = &self.buf[self.start..];
        if avail.len() < HEADER_LEN {
            self.compact();
            return Ok(None);
        }
        let word = |i: usize| u32::from_be_bytes([avail[4 * i], avail[4 * i + 1], avail[4 * i + 2], avail[4 * i + 3]]);
        let len = word(0);
        let Some(payload_len) = (len as usize).checked_sub(HEADER_LEN) else {
            return Err(FramingError::Short(len));
        };
        if payload_len > MAX_PAYLOAD {
            return Err(FramingError::TooLong(len));
        }
        let total = HEADER_LEN + payload_len + padding(payload_len);
        if avail.len() < total {
            self.compact();
            return Ok(None);
        }
        let msg = Incoming {
            tv: TimeVal { sec: word(1), usec: word(2) },
            sender: word(3) as i32,
            msg_type: word(4) as i32,
            payload: avail[HEADER_LEN..HEADER_LEN + payload_len].to_vec(),
        };
        self.start += total;
        Ok(Some(msg))
    }

    fn compact(&mut self) {
        if self.start > 0 {
            self.buf.drain(..self.start);
            self.start = 0;
        }
    }
}

/// What to do about a peer's message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PeerAction {
    /// Nothing (descriptions, ignored offers, messages of types we do not serve).
    None,
    /// Answer a ping: send a pong from our sender with this id.
    Pong(i32),
    /// A system message that could not be read (counted; the connection goes on).
    Malformed(&'static str),
    /// The peer asked us to keep log files (we do not).
    LogRequest,
}

/// What a peer has told us about itself: its sender and type names by its ids.
#[derive(Debug, Default)]
pub struct Peer {
    senders: HashMap<i32, String>,
    types: HashMap<i32, String>,
}

impl Peer {
    /// Take in one message; `ours` are our sender names by id.
    pub fn on_message(&mut self, msg: &Incoming, ours: &[String]) -> PeerAction {
        match msg.msg_type {
            SENDER_DESCRIPTION | TYPE_DESCRIPTION => {
                let Some(name) = parse_name(&msg.payload) else {
                    return PeerAction::Malformed("description");
                };
                let table = if msg.msg_type == SENDER_DESCRIPTION { &mut self.senders } else { &mut self.types };
                // VRPN's translation tables hold 2000 entries; more is not a VRPN peer.
                if table.len() >= 2000 && !table.contains_key(&msg.sender) {
                    return PeerAction::Malformed("too many descriptions");
                }
                table.insert(msg.sender, name);
                PeerAction::None
            }
            LOG_DESCRIPTION => PeerAction::LogRequest,
            t if t < 0 => PeerAction::None,
            t => {
                if self.types.get(&t).map(String::as_str) != Some(TYPE_PING) {
                    return PeerAction::None;
                }
                let Some(name) = self.senders.get(&msg.sender) else {
                    return PeerAction::None;
                };
                match ours.iter().position(|n| n == name) {
                    Some(id) => PeerAction::Pong(id as i32),
                    None => PeerAction::None,
                }
            }
        }
    }
}

/// Whether VRPN can carry `name` as a sender name.
fn valid_sender_name(name: &str) -> bool {
    !name.is_empty() && name.len() <= MAX_NAME_LEN && name.bytes().all(|b| b.is_ascii_graphic() && b != b'@')
}

/// Our senders and where each rigid body goes.
#[derive(Debug, Clone, PartialEq)]
struct Senders {
    /// Names by sender id.
    names: Vec<String>,
    /// Rigid body id -> (sensor in `Tracker0`, its own sender id).
    bodies: HashMap<u32, (i32, Option<i32>)>,
}

impl Senders {
    fn new(model: &StreamModel) -> Senders {
        let mut names = vec![TRACKER_SENDER.to_string(), MARKERS_SENDER.to_string()];
        let mut bodies = HashMap::new();
        for (k, (id, name)) in model.rigid_bodies.iter().enumerate().take(MAX_SENSORS) {
            let own = if !valid_sender_name(name) {
                tracing::warn!(
                    server = SERVER,
                    "rigid body {id} {name:?} cannot be a VRPN device name; it is sensor {k} of {TRACKER_SENDER} only"
                );
                None
            } else if names.iter().any(|n| n == name) {
                tracing::warn!(
                    server = SERVER,
                    "rigid body {id} {name:?} repeats another VRPN device name; it is sensor {k} of {TRACKER_SENDER} only"
                );
                None
            } else {
                names.push(name.clone());
                Some(names.len() as i32 - 1)
            };
            bodies.insert(*id, (k as i32, own));
        }
        Senders { names, bodies }
    }
}

/// Append the reports of one frame.
fn encode_frame(
    frame: &LiveFrame,
    senders: &Senders,
    slots: &Mutex<MarkerSensors>,
    tv: TimeVal,
    seq: &mut u32,
    out: &mut Vec<u8>,
) {
    for rb in frame.rigid_bodies.iter().filter(|rb| rb.tracked) {
        let Some(&(sensor, own)) = senders.bodies.get(&rb.id) else {
            continue;
        };
        let [w, x, y, z] = rb.orientation_wxyz;
        let quat = [x, y, z, w];
        push_message(out, tv, TRACKER_ID, POS_QUAT_ID, *seq, &pos_quat_payload(sensor, rb.position_m, quat));
        *seq = seq.wrapping_add(1);
        if let Some(sender) = own {
            push_message(out, tv, sender, POS_QUAT_ID, *seq, &pos_quat_payload(0, rb.position_m, quat));
            *seq = seq.wrapping_add(1);
        }
    }
    let mut slots = slots.lock().unwrap_or_else(PoisonError::into_inner);
    slots.release_stale(frame.frame_number);
    for m in &frame.markers {
        let Some(sensor) = slots.sensor(frame.frame_number, m.id) else {
            continue;
        };
        let payload = pos_quat_payload(sensor, m.position_m, [0.0, 0.0, 0.0, 1.0]);
        push_message(out, tv, MARKERS_ID, POS_QUAT_ID, *seq, &payload);
        *seq = seq.wrapping_add(1);
    }
}

/// The `Markers` sensor of each marker track, shared by all clients so that they all see the same
/// numbers: the track id itself while it is below [`MAX_SENSORS`] and free, else the lowest free sensor;
/// a track keeps its sensor while it is tracked, and the sensor is freed once the track has not been
/// seen for `hold_frames` frames.
#[derive(Debug)]
struct MarkerSensors {
    /// Track id -> (sensor, newest frame it was seen in).
    by_track: HashMap<u32, (i32, u64)>,
    used: Vec<bool>,
    hold_frames: u64,
    newest_frame: u64,
    full_warned: bool,
}

impl MarkerSensors {
    fn new(hold_frames: u64) -> MarkerSensors {
        MarkerSensors {
            by_track: HashMap::new(),
            used: vec![false; MAX_SENSORS],
            hold_frames: hold_frames.max(1),
            newest_frame: 0,
            full_warned: false,
        }
    }

    /// Free the sensors of tracks last seen more than `hold_frames` before `frame` (only when `frame` is
    /// the newest yet: a client behind the others does not free anything).
    fn release_stale(&mut self, frame: u64) {
        if frame <= self.newest_frame {
            return;
        }
        self.newest_frame = frame;
        let (used, hold) = (&mut self.used, self.hold_frames);
        self.by_track.retain(|_, &mut (sensor, seen)| {
            let keep = seen.saturating_add(hold) >= frame;
            if !keep {
                used[sensor as usize] = false;
            }
            keep
        });
    }

    /// The sensor of `track` seen in `frame`; `None` when all sensors are taken.
    fn sensor(&mut self, frame: u64, track: u32) -> Option<i32> {
        if let Some((sensor, seen)) = self.by_track.get_mut(&track) {
            *seen = (*seen).max(frame);
            return Some(*sensor);
        }
        let own = track as usize;
        let slot = if own < MAX_SENSORS && !self.used[own] {
            own
        } else if let Some(free) = self.used.iter().position(|u| !u) {
            free
        } else {
            if !self.full_warned {
                self.full_warned = true;
                tracing::warn!(
                    server = SERVER,
                    "more than {MAX_SENSORS} markers tracked at once; VRPN clients get the first {MAX_SENSORS}"
                );
            }
            return None;
        };
        self.used[slot] = true;
        self.by_track.insert(track, (slot as i32, frame));
        Some(slot as i32)
    }
}

/// Append our sender and type descriptions.
fn encode_descriptions(senders: &Senders, tv: TimeVal, seq: &mut u32, out: &mut Vec<u8>) {
    for (id, name) in senders.names.iter().enumerate() {
        push_message(out, tv, id as i32, SENDER_DESCRIPTION, *seq, &name_payload(name));
        *seq = seq.wrapping_add(1);
    }
    for (id, name) in TYPES.iter().enumerate() {
        push_message(out, tv, id as i32, TYPE_DESCRIPTION, *seq, &name_payload(name));
        *seq = seq.wrapping_add(1);
    }
}

/// Parse a connect-back request `"<host> <port>\0"`: the port, when the request is well formed (port at
/// least 1024, host of letters, digits and dots, as VRPN checks).
pub fn parse_connect_request(datagram: &[u8]) -> Option<u16> {
    let text = datagram.split(|&b| b == 0).next().unwrap_or(datagram);
    let text = std::str::from_utf8(text).ok()?;
    let mut words = text.split_ascii_whitespace();
    let host = words.next()?;
    let port: u16 = words.next()?.parse().ok()?;
    let host_ok = host.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'.');
    (host_ok && port >= 1024).then_some(port)
}

struct Shared {
    ctx: StreamContext,
    clock: WallClock,
    senders: Senders,
    markers: Mutex<MarkerSensors>,
}

enum Conn {
    Accepted(TcpStream),
    CallBack(SocketAddr),
}

/// Start the server: an acceptor thread (TCP accepts, UDP connect-back requests) and one thread (plus a
/// reader) per client.
pub fn start(cfg: &VrpnConfig, ctx: StreamContext) -> Result<ServerHandle, StreamError> {
    let bind_err = |source| StreamError::Bind { server: SERVER, endpoint: cfg.address.to_string(), source };
    let listener = TcpListener::bind(cfg.address).map_err(bind_err)?;
    listener.set_nonblocking(true).map_err(bind_err)?;
    let local = listener.local_addr().map_err(bind_err)?;
    let udp = match UdpSocket::bind(local).and_then(|u| u.set_read_timeout(Some(POLL)).map(|()| u)) {
        Ok(u) => Some(u),
        Err(e) => {
            tracing::warn!(
                server = SERVER,
                "cannot listen for UDP connection requests on {local}: {e}; only tcp:// clients can connect"
            );
            None
        }
    };
    let endpoint = match udp {
        Some(_) => format!("{local} (TCP, UDP connect-back)"),
        None => format!("{local} (TCP only)"),
    };
    let stats = ctx.stats.clone();
    // A marker's sensor is freed one second after its track was last seen.
    let hold_frames = ctx.model.frame_rate_hz.max(1.0).ceil() as u64;
    let shared = Arc::new(Shared {
        senders: Senders::new(&ctx.model),
        clock: WallClock::measure(),
        markers: Mutex::new(MarkerSensors::new(hold_frames)),
        ctx,
    });
    let handle = std::thread::Builder::new()
        .name("stream-vrpn".into())
        .spawn(move || accept_loop(&listener, udp.as_ref(), &shared))
        .map_err(|source| StreamError::Thread { server: SERVER, source })?;
    Ok(ServerHandle { name: SERVER, endpoint, stats, threads: vec![handle] })
}

fn accept_loop(listener: &TcpListener, udp: Option<&UdpSocket>, sh: &Arc<Shared>) {
    let mut clients: Vec<JoinHandle<()>> = Vec::new();
    let mut requests = Requests::default();
    let mut datagram = [0u8; 256];
    while !sh.ctx.stop.load(Ordering::Relaxed) {
        loop {
            match listener.accept() {
                Ok((stream, peer)) => spawn_client(Conn::Accepted(stream), peer, sh, &mut clients),
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => {
                    // Out of descriptors, a connection reset before accept: try again next time.
                    tracing::warn!(server = SERVER, "accept failed: {e}");
                    break;
                }
            }
        }
        match udp {
            Some(udp) => match udp.recv_from(&mut datagram) {
                Ok((n, from)) => {
                    on_connect_request(&datagram[..n], from, sh, &mut requests, &mut clients);
                }
                Err(e) if matches!(e.kind(), io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut) => {}
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => {
                    tracing::debug!(server = SERVER, "UDP receive failed: {e}");
                    std::thread::sleep(POLL);
                }
            },
            None => std::thread::sleep(POLL),
        }
        let (done, running): (Vec<_>, Vec<_>) = clients.into_iter().partition(|h| h.is_finished());
        clients = running;
        for h in done {
            if h.join().is_err() {
                tracing::error!(server = SERVER, "client thread panicked");
            }
        }
    }
    for h in clients {
        if h.join().is_err() {
            tracing::error!(server = SERVER, "client thread panicked");
        }
    }
}

/// Connect-back requests seen lately.
#[derive(Default)]
struct Requests {
    /// Addresses called back, and when.
    recent: HashMap<SocketAddr, Instant>,
    /// When a malformed request was last logged.
    malformed_warned: Option<Instant>,
}

fn on_connect_request(
    datagram: &[u8],
    from: SocketAddr,
    sh: &Arc<Shared>,
    requests: &mut Requests,
    clients: &mut Vec<JoinHandle<()>>,
) {
    let now = Instant::now();
    let Some(port) = parse_connect_request(datagram) else {
        sh.ctx.stats.bad_requests.fetch_add(1, Ordering::Relaxed);
        let text = String::from_utf8_lossy(&datagram[..datagram.len().min(64)]);
        // A device on the network lobbing junk at the port would otherwise fill the log.
        if requests.malformed_warned.is_none_or(|t| now.duration_since(t) >= MALFORMED_LOG_EVERY) {
            requests.malformed_warned = Some(now);
            tracing::warn!(
                server = SERVER,
                "malformed connection request from {from}: {text:?} (further ones for {} s are only counted)",
                MALFORMED_LOG_EVERY.as_secs()
            );
        } else {
            tracing::debug!(server = SERVER, "malformed connection request from {from}: {text:?}");
        }
        return;
    };
    let target = SocketAddr::new(from.ip(), port);
    requests.recent.retain(|_, t| now.duration_since(*t) < LOB_REPEAT);
    if requests.recent.contains_key(&target) {
        return;
    }
    requests.recent.insert(target, now);
    tracing::info!(server = SERVER, "connection request from {from}: calling back {target}");
    spawn_client(Conn::CallBack(target), target, sh, clients);
}

fn spawn_client(conn: Conn, peer: SocketAddr, sh: &Arc<Shared>, clients: &mut Vec<JoinHandle<()>>) {
    let sh2 = sh.clone();
    match std::thread::Builder::new().name("stream-vrpn-client".into()).spawn(move || client_main(conn, peer, &sh2)) {
        Ok(h) => clients.push(h),
        Err(e) => {
            sh.ctx.stats.clients_refused.fetch_add(1, Ordering::Relaxed);
            tracing::error!(server = SERVER, "cannot start a thread for client {peer}: {e}; refused");
        }
    }
}

/// Why a send did not complete.
enum SendError {
    /// Blocked longer than the client timeout.
    Stuck,
    /// The run is ending.
    Stopped,
    /// The connection failed.
    Io(io::Error),
}

/// Write all of `buf`, giving up when the client still has not taken all of it `timeout` after the send
/// started, or when the run stops. The socket's write timeout is [`POLL`], so a blocked write returns in
/// time to look at both.
fn send_all(stream: &mut TcpStream, buf: &[u8], timeout: Duration, stop: &AtomicBool) -> Result<(), SendError> {
    let started = Instant::now();
    let mut off = 0;
    while off < buf.len() {
        match stream.write(&buf[off..]) {
            Ok(0) => return Err(SendError::Io(io::ErrorKind::WriteZero.into())),
            Ok(n) => off += n,
            Err(e) if matches!(e.kind(), io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut) => {
                if started.elapsed() >= timeout {
                    return Err(SendError::Stuck);
                }
                if stop.load(Ordering::Relaxed) {
                    return Err(SendError::Stopped);
                }
            }
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(SendError::Io(e)),
        }
    }
    Ok(())
}

/// Why the handshake read did not complete.
enum ReadError {
    Closed,
    TimedOut,
    Stopped,
    Io(io::Error),
}

fn read_exact_until(
    stream: &mut TcpStream,
    buf: &mut [u8],
    deadline: Instant,
    stop: &AtomicBool,
) -> Result<(), ReadError> {
    let mut off = 0;
    while off < buf.len() {
        match stream.read(&mut buf[off..]) {
            Ok(0) => return Err(ReadError::Closed),
            Ok(n) => off += n,
            Err(e) if matches!(e.kind(), io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut) => {}
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(ReadError::Io(e)),
        }
        if off < buf.len() {
            if stop.load(Ordering::Relaxed) {
                return Err(ReadError::Stopped);
            }
            if Instant::now() >= deadline {
                return Err(ReadError::TimedOut);
            }
        }
    }
    Ok(())
}

fn client_main(conn: Conn, peer: SocketAddr, sh: &Shared) {
    let stats = &sh.ctx.stats;
    let mut stream = match conn {
        Conn::Accepted(s) => s,
        Conn::CallBack(addr) => match TcpStream::connect_timeout(&addr, CONNECT_BACK_TIMEOUT) {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!(server = SERVER, "cannot call back {addr}: {e}");
                return;
            }
        },
    };
    stats.clients_total.fetch_add(1, Ordering::Relaxed);
    let setup = stream
        .set_nonblocking(false)
        .and_then(|()| stream.set_nodelay(true))
        .and_then(|()| stream.set_write_timeout(Some(POLL)))
        .and_then(|()| stream.set_read_timeout(Some(POLL)));
    if let Err(e) = setup {
        tracing::warn!(server = SERVER, "client {peer}: cannot set up the socket: {e}");
        return;
    }
    if let Some(q) = serve(&mut stream, peer, sh) {
        sh.ctx.hub.unsubscribe(&q);
    }
    let _ = stream.shutdown(Shutdown::Both);
}

enum FromReader {
    Pong(i32),
    Malformed(&'static str),
    Garbage(FramingError),
    Closed,
}

/// The connection after the socket is set up: handshake, descriptions, reports. Returns the client's
/// queue (to unsubscribe) once it subscribed.
fn serve(stream: &mut TcpStream, peer: SocketAddr, sh: &Shared) -> Option<Arc<FrameQueue>> {
    let ctx = &sh.ctx;
    let stats = &ctx.stats;
    let timeout = ctx.client_timeout;
    // Both sides send their cookie first, then read the other's.
    if let Err(e) = send_all(stream, &cookie(), timeout, &ctx.stop) {
        if let SendError::Io(e) = e {
            tracing::info!(server = SERVER, "client {peer} left before the cookie: {e}");
        }
        return None;
    }
    let mut theirs = [0u8; COOKIE_LEN];
    let deadline = Instant::now() + timeout.max(Duration::from_secs(1));
    match read_exact_until(stream, &mut theirs, deadline, &ctx.stop) {
        Ok(()) => {}
        Err(ReadError::Stopped) => return None,
        Err(ReadError::TimedOut) => {
            stats.clients_refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(server = SERVER, "client {peer} sent no VRPN cookie in time; disconnected");
            return None;
        }
        Err(ReadError::Closed) => {
            tracing::info!(server = SERVER, "client {peer} closed before sending its cookie");
            return None;
        }
        Err(ReadError::Io(e)) => {
            tracing::info!(server = SERVER, "client {peer}: {e}");
            return None;
        }
    }
    let cookie = match check_cookie(&theirs) {
        Ok(c) => c,
        Err(e) => {
            stats.bad_requests.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(
                server = SERVER,
                "client {peer} refused: {e}; mocapd speaks {:?}",
                String::from_utf8_lossy(MAGIC)
            );
            return None;
        }
    };
    if cookie.minor_differs {
        tracing::warn!(
            server = SERVER,
            "client {peer} speaks {:?}, we speak {:?}: minor versions differ (not normally a problem)",
            cookie.text,
            String::from_utf8_lossy(MAGIC)
        );
    }
    if cookie.log_mode != 0 {
        tracing::info!(
            server = SERVER,
            "client {peer} asks for VRPN log files (mode {}); mocapd does not write them",
            cookie.log_mode
        );
    }
    let mut seq = 0u32;
    let mut out = Vec::with_capacity(4096);
    encode_descriptions(&sh.senders, sh.clock.timeval(monotonic_now()), &mut seq, &mut out);
    if let Err(e) = send_all(stream, &out, timeout, &ctx.stop) {
        report_send_error(e, peer, sh);
        return None;
    }
    let reader_stream = match stream.try_clone() {
        Ok(s) => s,
        Err(e) => {
            tracing::warn!(server = SERVER, "client {peer}: cannot share the socket: {e}");
            return None;
        }
    };
    let (tx, rx) = mpsc::channel();
    let names = sh.senders.names.clone();
    let stop = ctx.stop.clone();
    let reader = match std::thread::Builder::new()
        .name("stream-vrpn-read".into())
        .spawn(move || reader_loop(reader_stream, &tx, &stop, &names))
    {
        Ok(h) => h,
        Err(e) => {
            stats.clients_refused.fetch_add(1, Ordering::Relaxed);
            tracing::error!(server = SERVER, "cannot start a reader for client {peer}: {e}; refused");
            return None;
        }
    };
    let queue = ctx.hub.subscribe(ctx.queue_frames);
    stats.clients.fetch_add(1, Ordering::Relaxed);
    tracing::info!(server = SERVER, "client {peer} connected ({})", cookie.text);
    write_loop(stream, peer, sh, &queue, &rx, &mut seq);
    stats.clients.fetch_sub(1, Ordering::Relaxed);
    // Wake the reader (a read on a shut-down socket returns at once) and wait for it.
    let _ = stream.shutdown(Shutdown::Both);
    if reader.join().is_err() {
        tracing::error!(server = SERVER, "reader thread of client {peer} panicked");
    }
    Some(queue)
}

fn report_send_error(e: SendError, peer: SocketAddr, sh: &Shared) {
    match e {
        SendError::Stuck => {
            sh.ctx.stats.clients_refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(
                server = SERVER,
                "client {peer} took nothing for {} ms; disconnected",
                sh.ctx.client_timeout.as_millis()
            );
        }
        SendError::Stopped => {}
        SendError::Io(e) => tracing::info!(server = SERVER, "client {peer} gone: {e}"),
    }
}

fn write_loop(
    stream: &mut TcpStream,
    peer: SocketAddr,
    sh: &Shared,
    queue: &FrameQueue,
    rx: &mpsc::Receiver<FromReader>,
    seq: &mut u32,
) {
    let ctx = &sh.ctx;
    let stats = &ctx.stats;
    let mut out = Vec::with_capacity(4096);
    let mut queue_dropped = 0u64;
    loop {
        if ctx.stop.load(Ordering::Relaxed) {
            return;
        }
        out.clear();
        loop {
            match rx.try_recv() {
                Ok(FromReader::Pong(sender)) => {
                    push_message(&mut out, sh.clock.timeval(monotonic_now()), sender, PONG_ID, *seq, &[]);
                    *seq = seq.wrapping_add(1);
                }
                Ok(FromReader::Malformed(what)) => {
                    stats.bad_requests.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(server = SERVER, "client {peer} sent a malformed {what}; skipped");
                }
                Ok(FromReader::Garbage(e)) => {
                    stats.bad_requests.fetch_add(1, Ordering::Relaxed);
                    stats.clients_refused.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(server = SERVER, "client {peer} sent garbage ({e}); disconnected");
                    return;
                }
                Ok(FromReader::Closed) | Err(mpsc::TryRecvError::Disconnected) => {
                    tracing::info!(server = SERVER, "client {peer} disconnected");
                    return;
                }
                Err(mpsc::TryRecvError::Empty) => break,
            }
        }
        if !out.is_empty() {
            if let Err(e) = send_all(stream, &out, ctx.client_timeout, &ctx.stop) {
                report_send_error(e, peer, sh);
                return;
            }
            out.clear();
        }
        let Some(frame) = queue.recv(POLL) else {
            if queue.is_closed() {
                return;
            }
            continue;
        };
        encode_frame(&frame, &sh.senders, &sh.markers, sh.clock.timeval(frame.capture_time), seq, &mut out);
        let dropped_now = queue.dropped();
        if dropped_now > queue_dropped {
            stats.frames_dropped.fetch_add(dropped_now - queue_dropped, Ordering::Relaxed);
            queue_dropped = dropped_now;
        }
        if out.is_empty() {
            continue;
        }
        match send_all(stream, &out, ctx.client_timeout, &ctx.stop) {
            Ok(()) => stats.sent_frame(out.len(), &frame),
            Err(e) => {
                if matches!(e, SendError::Stuck) {
                    stats.frames_dropped.fetch_add(1, Ordering::Relaxed);
                }
                report_send_error(e, peer, sh);
                return;
            }
        }
    }
}

fn reader_loop(mut stream: TcpStream, tx: &mpsc::Sender<FromReader>, stop: &AtomicBool, ours: &[String]) {
    let mut decoder = Decoder::default();
    let mut peer = Peer::default();
    let mut buf = [0u8; 4096];
    while !stop.load(Ordering::Relaxed) {
        let n = match stream.read(&mut buf) {
            Ok(0) => {
                let _ = tx.send(FromReader::Closed);
                return;
            }
            Ok(n) => n,
            Err(e) if matches!(e.kind(), io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut) => continue,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(_) => {
                let _ = tx.send(FromReader::Closed);
                return;
            }
        };
        decoder.extend(&buf[..n]);
        loop {
            let event = match decoder.next_message() {
                Ok(Some(msg)) => match peer.on_message(&msg, ours) {
                    PeerAction::None => continue,
                    PeerAction::LogRequest => {
                        tracing::debug!(server = SERVER, "ignoring a request to keep VRPN log files");
                        continue;
                    }
                    PeerAction::Pong(id) => FromReader::Pong(id),
                    PeerAction::Malformed(what) => FromReader::Malformed(what),
                },
                Ok(None) => break,
                Err(e) => {
                    let _ = tx.send(FromReader::Garbage(e));
                    return;
                }
            };
            if tx.send(event).is_err() {
                return;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stream::{LiveMarker, LiveRigidBody, ServerStats, StreamHub};
    use std::net::{IpAddr, Ipv4Addr};

    fn latency_count(stats: &ServerStats) -> u64 {
        stats.latency.lock().unwrap_or_else(PoisonError::into_inner).count()
    }

    #[test]
    fn cookie_bytes() {
        let c = cookie();
        assert_eq!(&c, b"vrpn: ver. 07.35  0\0\0\0\0\0");
        assert_eq!(c.len(), 24);
        assert_eq!(
            check_cookie(&c),
            Ok(PeerCookie { text: "vrpn: ver. 07.35  0".into(), minor_differs: false, log_mode: 0 })
        );
        let minor = *b"vrpn: ver. 07.22  0\0\0\0\0\0";
        assert!(check_cookie(&minor).unwrap().minor_differs);
        let logging = *b"vrpn: ver. 07.35  3\0\0\0\0\0";
        assert_eq!(check_cookie(&logging).unwrap().log_mode, 3);
        for bad in [
            *b"vrpn: ver. 06.00  0\0\0\0\0\0",
            *b"vrpn: ver. 08.35  0\0\0\0\0\0",
            *b"VRPN: ver. 07.35  0\0\0\0\0\0",
            *b"GET / HTTP/1.1\r\nHost: \r\n",
            [0u8; 24],
            [0xffu8; 24],
        ] {
            assert!(matches!(check_cookie(&bad), Err(CookieError::Version(_))), "{bad:?}");
        }
        assert_eq!(
            check_cookie(b"vrpn: ver. 06.00  0\0\0\0\0\0").unwrap_err().to_string(),
            "cookie \"vrpn: ver. 06.00  0\" is not VRPN 07.xx (another major version, or not VRPN)"
        );
        assert!(matches!(check_cookie(b"vrpn: ver. 07.35  9\0\0\0\0\0"), Err(CookieError::LogMode { byte: b'9', .. })));
    }

    #[test]
    fn message_header_fixture() {
        let mut out = Vec::new();
        push_message(&mut out, TimeVal { sec: 0x6543_2100, usec: 999_999 }, 2, -1, 7, b"abc");
        #[rustfmt::skip]
        let want: &[u8] = &[
            0x00, 0x00, 0x00, 0x1b, // len = 24 + 3
            0x65, 0x43, 0x21, 0x00, // tv_sec
            0x00, 0x0f, 0x42, 0x3f, // tv_usec = 999999
            0x00, 0x00, 0x00, 0x02, // sender
            0xff, 0xff, 0xff, 0xff, // type -1
            0x00, 0x00, 0x00, 0x07, // sequence number (VRPN's header padding word)
            b'a', b'b', b'c', 0, 0, 0, 0, 0, // payload padded to 8
        ];
        assert_eq!(out, want);
        let mut d = Decoder::default();
        d.extend(&out[..10]);
        assert_eq!(d.next_message(), Ok(None));
        d.extend(&out[10..]);
        let m = d.next_message().unwrap().unwrap();
        assert_eq!(
            (m.tv, m.sender, m.msg_type, m.payload.as_slice()),
            (TimeVal { sec: 0x6543_2100, usec: 999_999 }, 2, -1, &b"abc"[..])
        );
        assert_eq!(d.next_message(), Ok(None));
        // A payload that is a multiple of 8 gets no padding; an empty one neither.
        let mut out = Vec::new();
        push_message(&mut out, TimeVal::default(), 0, 1, 0, &[]);
        push_message(&mut out, TimeVal::default(), 0, 1, 1, &[9; 16]);
        assert_eq!(out.len(), 24 + 24 + 16);
        assert_eq!(&out[24..28], &[0, 0, 0, 40]);
    }

    #[test]
    fn description_fixture() {
        assert_eq!(name_payload("Tracker0"), b"\0\0\0\x09Tracker0\0");
        assert_eq!(parse_name(b"\0\0\0\x09Tracker0\0"), Some("Tracker0".into()));
        assert_eq!(parse_name(b"\0\0\0\x09Track"), None);
        assert_eq!(parse_name(b"\0\0"), None);
        assert_eq!(parse_name(b"\xff\xff\xff\xffTracker0\0"), None);
    }

    #[test]
    fn pos_quat_payload_fixture() {
        let p = pos_quat_payload(3, [1.0, -2.0, 0.5], [0.0, 0.0, 0.0, 1.0]);
        #[rustfmt::skip]
        let want: [u8; 64] = [
            0, 0, 0, 3,  0, 0, 0, 3,                    // sensor, sensor again (alignment)
            0x3f, 0xf0, 0, 0, 0, 0, 0, 0,               //  1.0
            0xc0, 0x00, 0, 0, 0, 0, 0, 0,               // -2.0
            0x3f, 0xe0, 0, 0, 0, 0, 0, 0,               //  0.5
            0, 0, 0, 0, 0, 0, 0, 0,                     // qx 0
            0, 0, 0, 0, 0, 0, 0, 0,                     // qy 0
            0, 0, 0, 0, 0, 0, 0, 0,                     // qz 0
            0x3f, 0xf0, 0, 0, 0, 0, 0, 0,               // qw 1
        ];
        assert_eq!(p, want);
    }

    #[test]
    fn wall_clock_conversion() {
        let c = WallClock::from_offset_ns(1_700_000_000_000_000_000);
        assert_eq!(c.timeval(HostTime(1_234_567_891)), TimeVal { sec: 1_700_000_001, usec: 234_567 });
        let m = WallClock::measure();
        let now = m.timeval(monotonic_now());
        let wall = realtime_now_ns();
        let diff = wall / 1000 - (i64::from(now.sec) * 1_000_000 + i64::from(now.usec));
        assert!(diff.abs() < 10_000, "{diff} us");
    }

    #[test]
    fn connect_requests() {
        assert_eq!(parse_connect_request(b"192.168.1.7 40000\0"), Some(40000));
        assert_eq!(parse_connect_request(b"myhost 3884"), Some(3884));
        assert_eq!(parse_connect_request(b"192.168.1.7 80\0"), None);
        assert_eq!(parse_connect_request(b"a;rm -rf 4000\0"), None);
        assert_eq!(parse_connect_request(b"host\0"), None);
        assert_eq!(parse_connect_request(b"host 99999\0"), None);
        assert_eq!(parse_connect_request(&[0xff; 40]), None);
        assert_eq!(parse_connect_request(b""), None);
    }

    #[test]
    fn peer_pings_get_pongs_from_the_same_device() {
        let ours: Vec<String> = vec!["Tracker0".into(), "Markers".into(), "tracker0".into()];
        let mut p = Peer::default();
        let msg = |sender, msg_type, payload: Vec<u8>| Incoming { tv: TimeVal::default(), sender, msg_type, payload };
        assert_eq!(p.on_message(&msg(5, SENDER_DESCRIPTION, name_payload("tracker0")), &ours), PeerAction::None);
        assert_eq!(p.on_message(&msg(9, TYPE_DESCRIPTION, name_payload(TYPE_PING)), &ours), PeerAction::None);
        assert_eq!(p.on_message(&msg(5, 9, vec![]), &ours), PeerAction::Pong(2));
        assert_eq!(p.on_message(&msg(6, 9, vec![]), &ours), PeerAction::None, "unknown sender");
        assert_eq!(p.on_message(&msg(5, 10, vec![]), &ours), PeerAction::None, "unknown type");
        assert_eq!(p.on_message(&msg(1, SENDER_DESCRIPTION, vec![1, 2]), &ours), PeerAction::Malformed("description"));
        assert_eq!(p.on_message(&msg(3, LOG_DESCRIPTION, vec![0; 10]), &ours), PeerAction::LogRequest);
        assert_eq!(p.on_message(&msg(4000, UDP_DESCRIPTION, b"127.0.0.1\0".to_vec()), &ours), PeerAction::None);
    }

    #[test]
    fn garbage_never_panics_the_decoder() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut rand = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let ours: Vec<String> = vec!["Tracker0".into()];
        for _ in 0..2000 {
            let mut d = Decoder::default();
            let mut p = Peer::default();
            let n = (rand() % 300) as usize;
            let mut bytes: Vec<u8> = (0..n).map(|_| rand() as u8).collect();
            if rand() % 2 == 0 && bytes.len() >= 4 {
                // A plausible length, to reach the payload paths.
                let len = 24 + (rand() % 64) as u32;
                bytes[..4].copy_from_slice(&len.to_be_bytes());
                if bytes.len() >= 20 {
                    bytes[16..20].copy_from_slice(&(-((rand() % 6) as i32)).to_be_bytes());
                }
            }
            for chunk in bytes.chunks(1 + (rand() % 17) as usize) {
                d.extend(chunk);
                while let Ok(Some(m)) = d.next_message() {
                    let _ = p.on_message(&m, &ours);
                }
            }
        }
    }

    #[test]
    fn senders_follow_the_model() {
        let model = StreamModel {
            frame_rate_hz: 120.0,
            cameras: 8,
            rigid_bodies: vec![
                (1, "tracker0".into()),
                (2, "Markers".into()),
                (3, "bad@name".into()),
                (4, "wand".into()),
            ],
            software: "test".into(),
        };
        let s = Senders::new(&model);
        assert_eq!(s.names, vec!["Tracker0", "Markers", "tracker0", "wand"]);
        assert_eq!(s.bodies[&1], (0, Some(2)));
        assert_eq!(s.bodies[&2], (1, None));
        assert_eq!(s.bodies[&3], (2, None));
        assert_eq!(s.bodies[&4], (3, Some(3)));
    }

    #[test]
    fn marker_sensors_stay_below_vrpn_limit() {
        let mut m = MarkerSensors::new(10);
        assert_eq!(m.sensor(1, 7), Some(7), "the track id when it fits");
        assert_eq!(m.sensor(1, 600), Some(0), "the lowest free sensor otherwise");
        assert_eq!(m.sensor(2, 600), Some(0), "kept while tracked");
        assert_eq!(m.sensor(2, 0), Some(1), "id 0's sensor is taken by track 600");
        m.release_stale(12);
        assert_eq!(
            m.sensor(12, 601),
            Some(2),
            "track 7, last seen in frame 1, is stale at 12: 601 takes the lowest free sensor"
        );
        m.release_stale(13);
        assert_eq!(m.sensor(13, 7), Some(7), "a track back after its sensor was freed gets it again if free");
        m.release_stale(30);
        assert_eq!(m.sensor(30, 900), Some(0), "everything stale: freed");
        for t in 1000..1499 {
            assert!(m.sensor(30, t).is_some_and(|s| (0..500).contains(&s)));
        }
        assert_eq!(m.sensor(30, 5000), None, "full");
        m.release_stale(29);
        assert_eq!(m.sensor(30, 5001), None, "an older frame frees nothing");
    }

    fn model() -> Arc<StreamModel> {
        Arc::new(StreamModel {
            frame_rate_hz: 120.0,
            cameras: 8,
            rigid_bodies: vec![(1, "tracker0".into())],
            software: "test".into(),
        })
    }

    fn frame(n: u64, markers: usize) -> Arc<LiveFrame> {
        Arc::new(LiveFrame {
            frame_number: n,
            stage_time_s: n as f64 / 120.0,
            capture_time: monotonic_now(),
            processed_time: monotonic_now(),
            markers: (0..markers)
                .map(|i| LiveMarker { id: i as u32, position_m: [i as f64, 1.0, 2.0], residual_m: 0.0, cameras: 3 })
                .collect(),
            rigid_bodies: vec![LiveRigidBody {
                id: 1,
                position_m: [0.1, 0.2, n as f64],
                orientation_wxyz: [0.5, 0.5, 0.5, 0.5],
                mean_error_m: 0.0,
                tracked: true,
            }],
            cameras_missing: 0,
            out_of_sync: 0,
            skeleton: None,
        })
    }

    struct Running {
        handle: ServerHandle,
        hub: Arc<StreamHub>,
        stop: Arc<AtomicBool>,
        addr: SocketAddr,
    }

    fn run_server(timeout: Duration) -> Running {
        let hub = Arc::new(StreamHub::new());
        let stop = Arc::new(AtomicBool::new(false));
        let ctx = StreamContext {
            hub: hub.clone(),
            model: model(),
            stats: Arc::new(ServerStats::default()),
            stop: stop.clone(),
            queue_frames: 16,
            client_timeout: timeout,
        };
        let cfg = VrpnConfig { enabled: true, address: SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), 0) };
        let handle = start(&cfg, ctx).unwrap();
        let addr: SocketAddr = handle.endpoint.split_whitespace().next().unwrap().parse().unwrap();
        Running { handle, hub, stop, addr }
    }

    fn stop_server(r: Running) -> Arc<ServerStats> {
        let t0 = Instant::now();
        r.stop.store(true, Ordering::Relaxed);
        r.hub.close();
        for t in r.handle.threads {
            t.join().unwrap();
        }
        assert!(t0.elapsed() < Duration::from_millis(300), "stopping took {:?}", t0.elapsed());
        r.handle.stats
    }

    /// Connect, swap cookies, return the stream with its read timeout set.
    fn handshake(addr: SocketAddr, ours: &[u8; 24]) -> (TcpStream, [u8; 24]) {
        let mut s = TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        s.write_all(ours).unwrap();
        let mut theirs = [0u8; 24];
        s.read_exact(&mut theirs).unwrap();
        (s, theirs)
    }

    fn read_message(s: &mut TcpStream, d: &mut Decoder) -> Incoming {
        let mut buf = [0u8; 65536];
        loop {
            if let Some(m) = d.next_message().unwrap() {
                return m;
            }
            let n = s.read(&mut buf).unwrap();
            assert!(n > 0, "server closed");
            d.extend(&buf[..n]);
        }
    }

    fn wait_for(what: &str, mut f: impl FnMut() -> bool) {
        let t0 = Instant::now();
        while !f() {
            assert!(t0.elapsed() < Duration::from_secs(5), "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    #[test]
    fn serves_descriptions_reports_and_pongs() {
        let r = run_server(Duration::from_secs(2));
        let (mut s, theirs) = handshake(r.addr, &cookie());
        assert_eq!(theirs, cookie());
        let mut d = Decoder::default();
        let mut senders = HashMap::new();
        let mut types = HashMap::new();
        for _ in 0..5 {
            let m = read_message(&mut s, &mut d);
            let name = parse_name(&m.payload).unwrap();
            match m.msg_type {
                SENDER_DESCRIPTION => senders.insert(m.sender, name),
                TYPE_DESCRIPTION => types.insert(m.sender, name),
                t => panic!("type {t} before descriptions"),
            };
        }
        assert_eq!(senders[&0], "Tracker0");
        assert_eq!(senders[&1], "Markers");
        assert_eq!(senders[&2], "tracker0");
        assert_eq!(types[&0], TYPE_POS_QUAT);
        assert_eq!(types[&1], TYPE_PONG);
        // Ping as a VRPN client does: describe our sender and the ping type, then ping.
        let mut out = Vec::new();
        push_message(&mut out, TimeVal::default(), 0, SENDER_DESCRIPTION, 0, &name_payload("tracker0"));
        push_message(&mut out, TimeVal::default(), 3, TYPE_DESCRIPTION, 1, &name_payload(TYPE_PING));
        push_message(&mut out, TimeVal::default(), 0, 3, 2, &[]);
        s.write_all(&out).unwrap();
        let m = read_message(&mut s, &mut d);
        assert_eq!((m.sender, m.msg_type, m.payload.len()), (2, PONG_ID, 0));
        wait_for("subscriber", || r.handle.stats.clients.load(Ordering::Relaxed) == 1);
        let f = frame(7, 2);
        r.hub.publish(f.clone());
        let want_bytes = {
            let mut v = Vec::new();
            let mut seq = 0;
            let slots = Mutex::new(MarkerSensors::new(120));
            encode_frame(&f, &Senders::new(&model()), &slots, TimeVal::default(), &mut seq, &mut v);
            v.len()
        };
        let msgs: Vec<Incoming> = (0..4).map(|_| read_message(&mut s, &mut d)).collect();
        assert!(msgs.iter().all(|m| m.msg_type == POS_QUAT_ID && m.payload.len() == 64));
        assert_eq!(msgs.iter().map(|m| m.sender).collect::<Vec<_>>(), vec![0, 2, 1, 1]);
        assert_eq!(msgs[0].payload, pos_quat_payload(0, [0.1, 0.2, 7.0], [0.5, 0.5, 0.5, 0.5]));
        assert_eq!(msgs[3].payload, pos_quat_payload(1, [1.0, 1.0, 2.0], [0.0, 0.0, 0.0, 1.0]));
        let tv = msgs[0].tv;
        let back = i64::from(tv.sec) * 1_000_000_000 + i64::from(tv.usec) * 1000;
        let wall = realtime_now_ns();
        assert!((wall - back).abs() < 1_000_000_000, "stamp {tv:?} far from the wall clock");
        wait_for("stats", || latency_count(&r.handle.stats) == 1);
        assert_eq!(r.handle.stats.bytes_sent.load(Ordering::Relaxed), want_bytes as u64);
        drop(s);
        wait_for("disconnect", || r.handle.stats.clients.load(Ordering::Relaxed) == 0);
        let stats = stop_server(r);
        assert_eq!(stats.frames_sent.load(Ordering::Relaxed), 1);
        assert_eq!(stats.bad_requests.load(Ordering::Relaxed), 0);
    }

    #[test]
    fn refuses_other_major_versions_and_garbage() {
        let r = run_server(Duration::from_secs(2));
        let (mut s, theirs) = handshake(r.addr, b"vrpn: ver. 06.00  0\0\0\0\0\0");
        assert_eq!(theirs, cookie());
        let mut rest = Vec::new();
        s.read_to_end(&mut rest).unwrap();
        assert!(rest.is_empty(), "sent {} bytes after the cookie", rest.len());
        wait_for("bad request", || r.handle.stats.bad_requests.load(Ordering::Relaxed) == 1);
        // A good cookie, then a header whose length is below the header size.
        let (mut s, _) = handshake(r.addr, &cookie());
        s.write_all(&[0, 0, 0, 4, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20]).unwrap();
        wait_for("garbage", || r.handle.stats.bad_requests.load(Ordering::Relaxed) == 2);
        let mut rest = Vec::new();
        let _ = s.read_to_end(&mut rest);
        let stats = stop_server(r);
        assert_eq!(stats.clients_refused.load(Ordering::Relaxed), 1);
        assert_eq!(stats.clients_total.load(Ordering::Relaxed), 2);
    }

    #[test]
    fn connect_back_over_udp() {
        let r = run_server(Duration::from_secs(2));
        let listen = TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listen.local_addr().unwrap().port();
        let udp = UdpSocket::bind("127.0.0.1:0").unwrap();
        // The host in the text is ignored: the server calls back where the datagram came from.
        udp.send_to(format!("10.9.8.7 {port}\0").as_bytes(), r.addr).unwrap();
        udp.send_to(format!("10.9.8.7 {port}\0").as_bytes(), r.addr).unwrap();
        let (mut s, _) = listen.accept().unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        s.write_all(&cookie()).unwrap();
        let mut theirs = [0u8; 24];
        s.read_exact(&mut theirs).unwrap();
        assert_eq!(theirs, cookie());
        let mut d = Decoder::default();
        for _ in 0..5 {
            assert!(read_message(&mut s, &mut d).msg_type < 0);
        }
        wait_for("subscriber", || r.handle.stats.clients.load(Ordering::Relaxed) == 1);
        r.hub.publish(frame(1, 0));
        assert_eq!(read_message(&mut s, &mut d).msg_type, POS_QUAT_ID);
        udp.send_to(b"garbage", r.addr).unwrap();
        wait_for("bad request", || r.handle.stats.bad_requests.load(Ordering::Relaxed) == 1);
        let stats = stop_server(r);
        assert_eq!(stats.clients_total.load(Ordering::Relaxed), 1, "the repeated request was ignored");
    }

    #[test]
    fn a_stuck_client_is_dropped_without_holding_up_the_others() {
        let r = run_server(Duration::from_millis(300));
        let (stuck, _) = handshake(r.addr, &cookie());
        let (mut good, _) = handshake(r.addr, &cookie());
        wait_for("two subscribers", || r.handle.stats.clients.load(Ordering::Relaxed) == 2);
        let done = Arc::new(AtomicBool::new(false));
        let done2 = done.clone();
        let reader = std::thread::spawn(move || {
            let mut d = Decoder::default();
            let mut last = 0.0;
            let mut reports = 0u64;
            let mut buf = vec![0u8; 1 << 16];
            good.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
            loop {
                match good.read(&mut buf) {
                    Ok(0) => break,
                    Ok(n) => d.extend(&buf[..n]),
                    Err(_) if done2.load(Ordering::Relaxed) => break,
                    Err(_) => continue,
                }
                while let Some(m) = d.next_message().unwrap() {
                    if m.msg_type == POS_QUAT_ID && m.sender == TRACKER_ID {
                        reports += 1;
                        last = f64::from_be_bytes(m.payload[24..32].try_into().unwrap());
                    }
                }
            }
            (reports, last)
        });
        // 500 markers (the most a frame carries), ~45 kB a frame: the stuck client's socket buffers fill
        // within a few hundred frames.
        let t0 = Instant::now();
        let mut n = 0;
        while r.handle.stats.clients_refused.load(Ordering::Relaxed) == 0 || n < 400 {
            assert!(t0.elapsed() < Duration::from_secs(10), "the stuck client was never dropped");
            n += 1;
            r.hub.publish(frame(n, 3000));
            std::thread::sleep(Duration::from_millis(4));
        }
        std::thread::sleep(Duration::from_millis(300));
        done.store(true, Ordering::Relaxed);
        let stats = stop_server(r);
        let (reports, last) = reader.join().unwrap();
        drop(stuck);
        assert_eq!(stats.clients_refused.load(Ordering::Relaxed), 1);
        assert_eq!(last as u64, n, "the good client got the last frame");
        assert!(reports as f64 >= 0.9 * n as f64, "good client got {reports} of {n} frames");
    }
}
