//! The recorder: one thread per take, writing what the pipeline sends it to the take folder, flushing
//! every `flush-interval-ms` (the crash-loss bound), and guarding the disk.
//!
//! The pipeline never waits for the recorder (an unbounded channel: what was acquired is never
//! dropped for a slow disk). When a write fails, or the free space of the takes folder's file system
//! falls below half of `[recording] min-free-mb`, the recorder closes the take (MCAP finished when the
//! disk allows, `take.json` with the `error`), logs why, and ends; the daemon carries on without a take.
//! Everything flushed before stays readable.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mocap_drivers::time::monotonic_now;
use mocap_drivers::{HostTime, Sample};

use crate::take::{Frame3D, TakeDevice, TakeWriter};

/// What the pipeline sends the recorder.
pub enum RecMsg {
    /// A raw sample.
    Sample(Sample),
    /// A reconstructed frame.
    Frame(Frame3D),
    /// A device joined during the take.
    AddDevice(TakeDevice),
    /// A device was lost (its gap starts).
    Lost {
        /// Device name.
        device: String,
        /// Bus index.
        index: u16,
        /// When.
        at: HostTime,
        /// Why.
        reason: String,
    },
    /// A lost device is back.
    Back {
        /// Bus index.
        index: u16,
        /// When.
        at: HostTime,
    },
}

/// Figures of the take being written, shared with the control API and the metrics.
#[derive(Debug, Default)]
pub struct TakeProgress {
    /// Frames written.
    pub frames: AtomicU64,
    /// Bytes of `raw.mcap` on disk after the last flush.
    pub bytes: AtomicU64,
    /// Set when the recorder ended by itself (error or disk guard).
    pub ended: AtomicBool,
    /// Why it ended by itself.
    pub error: Mutex<Option<String>>,
}

impl TakeProgress {
    /// The error that ended the take early, if any.
    pub fn error(&self) -> Option<String> {
        self.error.lock().unwrap_or_else(PoisonError::into_inner).clone()
    }
}

/// A take being recorded.
pub struct ActiveTake {
    /// Take name.
    pub name: String,
    /// Session.
    pub session: String,
    /// Its folder.
    pub dir: PathBuf,
    /// When it started, CLOCK_MONOTONIC.
    pub started: HostTime,
    /// The recorder's channel.
    pub tx: mpsc::Sender<RecMsg>,
    /// Progress.
    pub progress: Arc<TakeProgress>,
    handle: JoinHandle<Result<PathBuf, String>>,
}

/// Disk guard settings.
#[derive(Debug, Clone, Copy)]
pub struct DiskGuard {
    /// The take is closed below this many free bytes.
    pub close_below_bytes: u64,
}

impl ActiveTake {
    /// Start the recorder thread for `writer`.
    pub fn start(
        writer: TakeWriter,
        name: String,
        session: String,
        flush: Duration,
        guard: DiskGuard,
    ) -> std::io::Result<ActiveTake> {
        let dir = writer.dir().to_path_buf();
        let (tx, rx) = mpsc::channel::<RecMsg>();
        let progress = Arc::new(TakeProgress::default());
        let p = progress.clone();
        let handle = std::thread::Builder::new()
            .name(format!("rec-{name}"))
            .spawn(move || recorder_loop(writer, rx, flush, guard, &p))?;
        Ok(ActiveTake { name, session, dir, started: monotonic_now(), tx, progress, handle })
    }

    /// Send the recorder something (ignored once it has ended by itself).
    pub fn send(&self, msg: RecMsg) {
        let _ = self.tx.send(msg);
    }

    /// Whether the recorder ended by itself (disk full, write error).
    pub fn ended(&self) -> bool {
        self.progress.ended.load(Ordering::Relaxed) || self.handle.is_finished()
    }

    /// Close the take: the recorder writes what is queued, finishes the files and ends. Returns the
    /// folder, or why the take did not close cleanly.
    pub fn finish(self) -> (PathBuf, Result<PathBuf, String>) {
        drop(self.tx);
        let r = match self.handle.join() {
            Ok(r) => r,
            Err(_) => Err("recorder thread panicked".into()),
        };
        (self.dir, r)
    }
}

/// Most samples of devices the take does not list yet that the recorder holds. A device that joins
/// mid-take (a camera added by a reload) starts streaming on the bus while the supervisor's report
/// that adds it to the take travels on another channel, so its first samples can arrive first; they
/// wait here and are written once the device is added.
const MAX_EARLY_SAMPLES: usize = 4096;

fn recorder_loop(
    mut writer: TakeWriter,
    rx: mpsc::Receiver<RecMsg>,
    flush: Duration,
    guard: DiskGuard,
    progress: &TakeProgress,
) -> Result<PathBuf, String> {
    let mut next_flush = Instant::now() + flush;
    let dir = writer.dir().to_path_buf();
    let mut early: Vec<Sample> = Vec::new();
    let fail = |writer: TakeWriter, why: String| -> Result<PathBuf, String> {
        tracing::error!("recording stopped: {why}; acquisition continues, the take keeps what was written");
        *progress.error.lock().unwrap_or_else(PoisonError::into_inner) = Some(why.clone());
        progress.ended.store(true, Ordering::Relaxed);
        if let Err(e) = writer.abandon(monotonic_now(), &why) {
            tracing::warn!("closing the take after the error also failed: {e}");
        }
        Err(why)
    };
    loop {
        let wait = next_flush.saturating_duration_since(Instant::now());
        match rx.recv_timeout(wait) {
            Ok(msg) => {
                let r = match &msg {
                    RecMsg::Sample(s) if !writer.lists_device(s.device.0) && early.len() < MAX_EARLY_SAMPLES => {
                        early.push(s.clone());
                        Ok(())
                    }
                    RecMsg::Sample(s) => writer.write_sample(s),
                    RecMsg::Frame(f) => writer.write_frame(f),
                    RecMsg::AddDevice(d) => writer.add_device(d.clone()).and_then(|()| {
                        let (now, wait): (Vec<Sample>, Vec<Sample>) =
                            early.drain(..).partition(|s| s.device.0 == d.index);
                        early = wait;
                        now.iter().try_for_each(|s| writer.write_sample(s))
                    }),
                    RecMsg::Lost { device, index, at, reason } => {
                        writer.device_lost(device, *index, *at, reason);
                        Ok(())
                    }
                    RecMsg::Back { index, at } => {
                        writer.device_back(*index, *at);
                        Ok(())
                    }
                };
                if let Err(e) = r {
                    return fail(writer, e.to_string());
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                if !early.is_empty() {
                    tracing::warn!(
                        samples = early.len(),
                        "samples of devices that never joined the take were not recorded"
                    );
                }
                break;
            }
        }
        if Instant::now() >= next_flush {
            if let Err(e) = writer.flush() {
                return fail(writer, e.to_string());
            }
            progress.frames.store(writer.frames(), Ordering::Relaxed);
            progress.bytes.store(writer.raw_bytes_on_disk(), Ordering::Relaxed);
            match crate::disk::free_bytes(&dir) {
                Ok(free) if free < guard.close_below_bytes => {
                    let why = format!(
                        "the disk of {} is nearly full ({} MiB free, below half of [recording] min-free-mb): \
                         take closed; free space, then start a new take",
                        dir.display(),
                        free >> 20
                    );
                    return fail(writer, why);
                }
                Ok(_) => {}
                Err(e) => tracing::debug!("cannot read free space of {}: {e}", dir.display()),
            }
            next_flush += flush;
            if next_flush < Instant::now() {
                next_flush = Instant::now() + flush;
            }
        }
    }
    progress.frames.store(writer.frames(), Ordering::Relaxed);
    writer.finish(monotonic_now()).map_err(|e| e.to_string())
}
