//! `source.pedal`: the foot pedal of human-in-the-loop correction. As in DexCap, a press of the
//! pedal toggles teleoperation: the first press hands control to the human (a
//! [`CorrectionEvent`] of kind `START`), the next hands it back to the policy (`END`), and so on.
//!
//! USB foot pedals are keyboards to Linux (a PCsensor FootSwitch types `b`), so one source serves
//! a pedal and a keyboard alike: it reads the evdev device of either (`device`, e.g.
//! `/dev/input/by-id/usb-PCsensor_FootSwitch-event-kbd` or `/dev/input/event3`), and counts as a
//! press a key event (`EV_KEY`) of the configured `key` with value 1 (a release, 0, and the
//! autorepeat of a held key, 2, are ignored; so are other keys and event types). Instead of a
//! device, a `script` of press times (seconds after the node's first step) simulates the pedal
//! for simulated runs and tests.
//!
//! # Reading the device
//! The device is opened read-only and non-blocking in `start` (an error names the path and the
//! OS error; reading `/dev/input` usually takes membership of the `input` group). Each step reads
//! what is there, without waiting, as `struct input_event` records ([`RECORD_BYTES`] each: a
//! `struct timeval`, then `u16` type, `u16` code, `i32` value). A read that ends inside a record
//! keeps the partial bytes until the rest arrives, so a short read never shifts the records after
//! it. When the device goes away (unplugged: `ENODEV`, or any other read error) the node counts it
//! (reject reason `device_lost`), reports it from housekeeping, keeps running and tries to reopen
//! the path every second ([`REOPEN_INTERVAL_NS`]).
//!
//! # Output
//! `pedal` ([`CorrectionEvent`]): `kind` START or END, `targets` the configured
//! [`correction_target`] bits, `source` `pedal` (device) or `script`, `note` `teleop on` / `teleop
//! off`, `capture_ns` the step time (the kernel's event stamps are on a clock the device chooses,
//! so they are not used).
//!
//! The node is periodic (`rate_hz`, e.g. 100); script presses fall on the first step at or after
//! their time, counted from the step count (`ctx.tick() * ctx.period_ns()`), so a scripted run is
//! the same on every machine. Whether teleoperation is on survives a hot swap.
//!
//! ```
//! use dexflow_operators::sources::pedal::PedalSource;
//! let d = dexflow_runtime::host::describe::<PedalSource>(
//!     &serde_json::json!({ "script": [1.0, 4.5] }),
//! )
//! .unwrap();
//! assert_eq!(d.outputs[0].name, "pedal");
//! // A device or a script, not both.
//! let both = serde_json::json!({ "script": [1.0], "device": "/dev/input/event3" });
//! assert!(dexflow_runtime::host::describe::<PedalSource>(&both).is_err());
//! ```

use std::ffi::CString;
use std::fs::File;
use std::io::{ErrorKind, Read};
use std::os::fd::FromRawFd;
use std::os::unix::ffi::OsStrExt;

use dexflow_runtime::operator::*;
use dexflow_schemas::{CorrectionEvent, FrameName, Message, correction_kind, correction_target};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Bytes of one `struct input_event` (24 on 64-bit Linux).
pub const RECORD_BYTES: usize = core::mem::size_of::<libc::input_event>();
/// The evdev event type of keys and buttons.
pub const EV_KEY: u16 = 1;
/// The largest evdev key code (`KEY_MAX`).
pub const KEY_MAX: u16 = 0x2ff;
/// The default `key`: 48, `KEY_B`, what a PCsensor FootSwitch sends out of the box.
pub const DEFAULT_KEY: u16 = 48;
/// How often a lost device is reopened, ns.
pub const REOPEN_INTERVAL_NS: u64 = 1_000_000_000;
/// Records read at most per system call.
const BUFFER_RECORDS: usize = 64;
/// Reads at most per step (a flood of events waits for the next step rather than holding this one).
const MAX_READS_PER_STEP: usize = 8;

const SOURCE_PEDAL: FrameName = FrameName::new("pedal");
const SOURCE_SCRIPT: FrameName = FrameName::new("script");
const NOTE_ON: FrameName = FrameName::new("teleop on");
const NOTE_OFF: FrameName = FrameName::new("teleop off");

/// What a takeover covers: one bit of [`correction_target`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Target {
    /// The left arm.
    LeftArm,
    /// The right arm.
    RightArm,
    /// The left hand.
    LeftHand,
    /// The right hand.
    RightHand,
}

impl Target {
    /// The [`correction_target`] bit.
    pub fn bit(self) -> u32 {
        match self {
            Target::LeftArm => correction_target::LEFT_ARM,
            Target::RightArm => correction_target::RIGHT_ARM,
            Target::LeftHand => correction_target::LEFT_HAND,
            Target::RightHand => correction_target::RIGHT_HAND,
        }
    }
}

fn default_key() -> u16 {
    DEFAULT_KEY
}
fn default_targets() -> Vec<Target> {
    vec![
        Target::LeftArm,
        Target::RightArm,
        Target::LeftHand,
        Target::RightHand,
    ]
}

/// Config of [`PedalSource`]. Exactly one of `device` and `script` is set.
#[derive(Debug, Clone, PartialEq, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PedalConfig {
    /// The evdev device of the pedal or keyboard, e.g.
    /// `/dev/input/by-id/usb-PCsensor_FootSwitch-event-kbd` (stable across reboots) or
    /// `/dev/input/event3` (`evtest` lists them).
    #[serde(default)]
    pub device: Option<String>,
    /// The evdev key code that counts as the pedal (1 to 767; `KEY_*` in
    /// `linux/input-event-codes.h`): default 48, `KEY_B`, what a PCsensor FootSwitch sends; 57 is
    /// `KEY_SPACE`, 30 `KEY_A`.
    #[serde(default = "default_key")]
    pub key: u16,
    /// Simulated presses instead of a device: seconds after the node's first step (finite, 0 or
    /// more; any order).
    #[serde(default)]
    pub script: Option<Vec<f64>>,
    /// What a takeover covers (`left_arm`, `right_arm`, `left_hand`, `right_hand`; at least one):
    /// by default all four.
    #[serde(default = "default_targets")]
    pub targets: Vec<Target>,
}

impl Default for PedalConfig {
    fn default() -> Self {
        Self {
            device: None,
            key: DEFAULT_KEY,
            script: Some(Vec::new()),
            targets: default_targets(),
        }
    }
}

/// One decoded `struct input_event` (the time is not kept).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InputEvent {
    /// `EV_KEY`, `EV_SYN`, ...
    pub kind: u16,
    /// The key code for `EV_KEY`.
    pub code: u16,
    /// 1 press, 0 release, 2 autorepeat for `EV_KEY`.
    pub value: i32,
}

impl InputEvent {
    /// Decodes one record of [`RECORD_BYTES`] (native byte order). Type, code and value are the
    /// last 8 bytes, after the time, whatever the size of `struct timeval`.
    pub fn decode(record: &[u8; RECORD_BYTES]) -> InputEvent {
        let t = RECORD_BYTES - 8;
        InputEvent {
            kind: u16::from_ne_bytes([record[t], record[t + 1]]),
            code: u16::from_ne_bytes([record[t + 2], record[t + 3]]),
            value: i32::from_ne_bytes([record[t + 4], record[t + 5], record[t + 6], record[t + 7]]),
        }
    }

    /// Encodes the record as the kernel writes it, with the time `sec`, `usec` (for tests and
    /// tools that feed a pedal).
    ///
    /// ```
    /// use dexflow_operators::sources::pedal::{EV_KEY, InputEvent};
    /// let e = InputEvent { kind: EV_KEY, code: 48, value: 1 };
    /// assert_eq!(InputEvent::decode(&e.encode(12, 345)), e);
    /// ```
    pub fn encode(&self, sec: i64, usec: i64) -> [u8; RECORD_BYTES] {
        let mut r = [0u8; RECORD_BYTES];
        // The time: two native words (64-bit: i64 sec, i64 usec).
        let word = (RECORD_BYTES - 8) / 2;
        r[..word].copy_from_slice(&sec.to_ne_bytes()[..word]);
        r[word..2 * word].copy_from_slice(&usec.to_ne_bytes()[..word]);
        let t = RECORD_BYTES - 8;
        r[t..t + 2].copy_from_slice(&self.kind.to_ne_bytes());
        r[t + 2..t + 4].copy_from_slice(&self.code.to_ne_bytes());
        r[t + 4..t + 8].copy_from_slice(&self.value.to_ne_bytes());
        r
    }

    /// Whether this is a press (not a release or an autorepeat) of `key`.
    pub fn is_press_of(&self, key: u16) -> bool {
        self.kind == EV_KEY && self.code == key && self.value == 1
    }
}

/// Opens `path` read-only and non-blocking without allocating (the path was converted before).
fn open_device(path: &CString) -> std::io::Result<File> {
    // SAFETY: `path` is a NUL-terminated string that outlives the call.
    let fd = unsafe {
        libc::open(
            path.as_ptr(),
            libc::O_RDONLY | libc::O_NONBLOCK | libc::O_CLOEXEC,
        )
    };
    if fd < 0 {
        return Err(std::io::Error::last_os_error());
    }
    // SAFETY: `fd` was just opened and is owned by nothing else.
    Ok(unsafe { File::from_raw_fd(fd) })
}

/// The non-blocking reader of an evdev device: whole records out of reads of any length, and the
/// reopening of a device that went away.
#[derive(Debug)]
pub struct DeviceReader {
    path: CString,
    file: Option<File>,
    buf: [u8; RECORD_BYTES * BUFFER_RECORDS],
    /// Bytes in `buf` of a record not complete yet.
    partial: usize,
    /// Times the device went away.
    lost: u64,
    /// Times it was opened again.
    reopened: u64,
    /// When to try reopening, ns (while the device is away).
    retry_at_ns: u64,
    /// The error of the last loss (an errno).
    last_errno: i32,
}

impl DeviceReader {
    /// Opens the device at `path`; the error says what to check.
    pub fn open(path: &str) -> Result<DeviceReader, InitError> {
        let c = CString::new(std::path::Path::new(path).as_os_str().as_bytes())
            .map_err(|_| InitError::config("device", format!("`{path}` contains a NUL byte")))?;
        let file = open_device(&c).map_err(|e| {
            let hint = match e.raw_os_error() {
                Some(libc::EACCES) | Some(libc::EPERM) => {
                    "; reading input devices takes membership of the `input` group \
                     (`sudo usermod -aG input $USER`, then log in again) or a udev rule"
                }
                Some(libc::ENOENT) => {
                    "; is the pedal plugged in? `ls /dev/input/by-id/` lists the devices"
                }
                _ => "",
            };
            InitError::Other(format!(
                "source.pedal: cannot open the input device `{path}`: {e}{hint}"
            ))
        })?;
        Ok(DeviceReader {
            path: c,
            file: Some(file),
            buf: [0; RECORD_BYTES * BUFFER_RECORDS],
            partial: 0,
            lost: 0,
            reopened: 0,
            retry_at_ns: 0,
            last_errno: 0,
        })
    }

    /// Times the device went away.
    pub fn lost(&self) -> u64 {
        self.lost
    }

    /// Times it was opened again after that.
    pub fn reopened(&self) -> u64 {
        self.reopened
    }

    /// Whether the device is open.
    pub fn is_open(&self) -> bool {
        self.file.is_some()
    }

    /// Bytes of an incomplete record held until the rest arrives.
    pub fn partial_bytes(&self) -> usize {
        self.partial
    }

    /// Closes the device after a read error `errno` at `now_ns`; it is reopened from
    /// `now_ns + REOPEN_INTERVAL_NS` on.
    pub fn lose(&mut self, now_ns: u64, errno: i32) {
        self.file = None;
        self.partial = 0;
        self.lost += 1;
        self.last_errno = errno;
        self.retry_at_ns = now_ns.saturating_add(REOPEN_INTERVAL_NS);
    }

    /// Reads what the device has at `now_ns`, without waiting, and hands each complete record to
    /// `f`, in order. Returns whether the device was lost in this call.
    pub fn poll(&mut self, now_ns: u64, mut f: impl FnMut(InputEvent)) -> bool {
        if self.file.is_none() {
            if now_ns < self.retry_at_ns {
                return false;
            }
            match open_device(&self.path) {
                Ok(file) => {
                    self.file = Some(file);
                    self.reopened += 1;
                }
                Err(_) => {
                    self.retry_at_ns = now_ns.saturating_add(REOPEN_INTERVAL_NS);
                    return false;
                }
            }
        }
        for _ in 0..MAX_READS_PER_STEP {
            let Some(file) = self.file.as_mut() else {
                return false;
            };
            let n = match file.read(&mut self.buf[self.partial..]) {
                // End of file (a regular file or a FIFO without a writer): nothing more now.
                Ok(0) => return false,
                Ok(n) => n,
                Err(e) if e.kind() == ErrorKind::WouldBlock => return false,
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(e) => {
                    self.lose(now_ns, e.raw_os_error().unwrap_or(0));
                    return true;
                }
            };
            let have = self.partial + n;
            let whole = have / RECORD_BYTES * RECORD_BYTES;
            for record in self.buf[..whole].chunks_exact(RECORD_BYTES) {
                let mut r = [0u8; RECORD_BYTES];
                r.copy_from_slice(record);
                f(InputEvent::decode(&r));
            }
            self.buf.copy_within(whole..have, 0);
            self.partial = have - whole;
        }
        false
    }
}

/// What survives a hot swap: whether the human has control.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PedalState {
    /// Teleoperation is on (the last event sent was START).
    pub teleop: bool,
}

#[derive(Debug)]
enum Mode {
    /// Not started yet (the path is opened in `start`).
    Device {
        path: String,
        reader: Option<Box<DeviceReader>>,
    },
    /// Press times, ns after the first step, sorted; the next one to fire.
    Script { presses_ns: Vec<u64>, next: usize },
}

/// The foot pedal (operator kind `source.pedal`); see the [module documentation](self).
#[derive(Debug)]
pub struct PedalSource {
    mode: Mode,
    key: u16,
    targets: u32,
    output: Output<CorrectionEvent>,
    device_lost: RejectReason,
    teleop: bool,
    first_ns: Option<u64>,
    /// Presses seen (device or script).
    presses: u64,
    reported_lost: u64,
    reported_reopened: u64,
}

impl PedalSource {
    /// Whether teleoperation is on.
    pub fn teleop(&self) -> bool {
        self.teleop
    }

    /// Presses seen so far.
    pub fn presses(&self) -> u64 {
        self.presses
    }

    /// The device reader (device mode, after `start`).
    pub fn reader(&self) -> Option<&DeviceReader> {
        match &self.mode {
            Mode::Device { reader, .. } => reader.as_deref(),
            Mode::Script { .. } => None,
        }
    }

    /// Toggles and publishes one press.
    fn press(&mut self, ctx: &Ctx<'_>, source: FrameName) -> Result<(), StepError> {
        self.teleop = !self.teleop;
        self.presses += 1;
        let mut e = CorrectionEvent::zeroed();
        e.header.capture_ns = ctx.now_ns();
        e.kind = if self.teleop {
            correction_kind::START
        } else {
            correction_kind::END
        };
        e.targets = self.targets;
        e.source = source;
        e.note = if self.teleop { NOTE_ON } else { NOTE_OFF };
        ctx.send(&self.output, &e)
    }
}

impl Operator for PedalSource {
    const KIND: &'static str = "source.pedal";
    type Config = PedalConfig;
    type State = PedalState;

    fn new(c: PedalConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        if !(1..=KEY_MAX).contains(&c.key) {
            return Err(InitError::config(
                "key",
                format!(
                    "{} is not a key code; expected 1 to {KEY_MAX} (`KEY_*` in \
                     linux/input-event-codes.h, e.g. 48 for KEY_B)",
                    c.key
                ),
            ));
        }
        if c.targets.is_empty() {
            return Err(InitError::config(
                "targets",
                "must name at least one of left_arm, right_arm, left_hand, right_hand",
            ));
        }
        let targets = c.targets.iter().fold(0, |bits, t| bits | t.bit());
        let mode = match (c.device, c.script) {
            (Some(path), None) => {
                if path.is_empty() {
                    return Err(InitError::config(
                        "device",
                        "must be the path of an input device, e.g. /dev/input/event3",
                    ));
                }
                Mode::Device { path, reader: None }
            }
            (None, Some(script)) => {
                let mut presses_ns = Vec::with_capacity(script.len());
                for (i, &t) in script.iter().enumerate() {
                    if !(0.0..1e9).contains(&t) {
                        return Err(InitError::Config {
                            path: vec![
                                dexflow_runtime::catalog::PathSegment::Key("script".into()),
                                dexflow_runtime::catalog::PathSegment::Index(i),
                            ],
                            message: format!(
                                "{t} is not a time; expected seconds after the start, 0 or more"
                            ),
                        });
                    }
                    presses_ns.push((t * 1e9).round() as u64);
                }
                presses_ns.sort_unstable();
                Mode::Script {
                    presses_ns,
                    next: 0,
                }
            }
            _ => {
                return Err(InitError::Config {
                    path: vec![],
                    message: "set exactly one of `device` (the pedal's input device) and \
                              `script` (simulated press times)"
                        .into(),
                });
            }
        };
        Ok(Self {
            mode,
            key: c.key,
            targets,
            output: ports.output("pedal"),
            device_lost: ports.reject_reason("device_lost"),
            teleop: false,
            first_ns: None,
            presses: 0,
            reported_lost: 0,
            reported_reopened: 0,
        })
    }

    fn start(&mut self) -> Result<(), InitError> {
        if let Mode::Device { path, reader } = &mut self.mode
            && reader.is_none()
        {
            *reader = Some(Box::new(DeviceReader::open(path)?));
        }
        Ok(())
    }

    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        let now = ctx.now_ns();
        let elapsed_ns = match ctx.period_ns() {
            Some(p) => ctx.tick().saturating_mul(p),
            None => now.saturating_sub(*self.first_ns.get_or_insert(now)),
        };
        let (presses, source) = match &mut self.mode {
            Mode::Script { presses_ns, next } => {
                let mut due = 0u32;
                while *next < presses_ns.len() && presses_ns[*next] <= elapsed_ns {
                    *next += 1;
                    due += 1;
                }
                (due, SOURCE_SCRIPT)
            }
            Mode::Device { reader, .. } => {
                let Some(reader) = reader.as_mut() else {
                    return Err(StepError::Fault("source.pedal stepped before start"));
                };
                let key = self.key;
                let mut presses = 0u32;
                if reader.poll(now, |e| presses += u32::from(e.is_press_of(key))) {
                    ctx.reject(self.device_lost);
                }
                (presses, SOURCE_PEDAL)
            }
        };
        let mut result = Ok(());
        for _ in 0..presses {
            // Every press toggles, even if an earlier send of this step failed.
            let r = self.press(ctx, source);
            result = result.and(r);
        }
        result.map(|()| Step::Continue)
    }

    fn housekeeping(&mut self) {
        let Mode::Device {
            path,
            reader: Some(reader),
        } = &self.mode
        else {
            return;
        };
        if reader.lost != self.reported_lost {
            eprintln!(
                "{}: the input device `{path}` went away ({}); reopening it every second",
                Self::KIND,
                std::io::Error::from_raw_os_error(reader.last_errno)
            );
            self.reported_lost = reader.lost;
        }
        if reader.reopened != self.reported_reopened {
            eprintln!("{}: the input device `{path}` is open again", Self::KIND);
            self.reported_reopened = reader.reopened;
        }
    }

    fn freeze(&self) -> PedalState {
        PedalState {
            teleop: self.teleop,
        }
    }

    fn thaw(&mut self, state: PedalState) {
        self.teleop = state.teleop;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_path(name: &str) -> std::path::PathBuf {
        std::env::temp_dir().join(format!("dexflow_pedal_{}_{name}", std::process::id()))
    }

    #[test]
    fn a_lost_device_is_reopened_every_second() {
        let path = temp_path("lost");
        std::fs::write(&path, []).unwrap();
        let mut r = DeviceReader::open(path.to_str().unwrap()).unwrap();
        let mut seen = Vec::new();
        assert!(!r.poll(0, |e| seen.push(e)));
        // The device goes away (as ENODEV from a read would say) and its path with it.
        r.lose(5, libc::ENODEV);
        std::fs::remove_file(&path).unwrap();
        assert!(!r.is_open());
        assert_eq!(r.lost(), 1);
        assert!(!r.poll(5 + REOPEN_INTERVAL_NS - 1, |e| seen.push(e)));
        assert_eq!(r.reopened(), 0, "not before a second has passed");
        assert!(!r.poll(5 + REOPEN_INTERVAL_NS, |e| seen.push(e)));
        assert_eq!(r.reopened(), 0, "the path is missing: tried and failed");
        // Plugged in again, with a press waiting.
        let press = InputEvent {
            kind: EV_KEY,
            code: DEFAULT_KEY,
            value: 1,
        };
        std::fs::write(&path, press.encode(1, 2)).unwrap();
        assert!(!r.poll(5 + 2 * REOPEN_INTERVAL_NS - 1, |e| seen.push(e)));
        assert_eq!(
            r.reopened(),
            0,
            "the next try is a second after the failed one"
        );
        assert!(!r.poll(5 + 2 * REOPEN_INTERVAL_NS, |e| seen.push(e)));
        assert_eq!(r.reopened(), 1);
        assert!(r.is_open());
        assert_eq!(seen, [press]);
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn a_read_error_loses_the_device() {
        // Reading a directory fails (EISDIR): the reader counts a loss instead of panicking.
        let dir = temp_path("dir");
        std::fs::create_dir_all(&dir).unwrap();
        let mut r = DeviceReader::open(dir.to_str().unwrap()).unwrap();
        assert!(r.poll(7, |_| panic!("no events from a directory")));
        assert_eq!(r.lost(), 1);
        assert!(!r.is_open());
        std::fs::remove_dir(&dir).unwrap();
    }
}
