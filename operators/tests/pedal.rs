//! `source.pedal` hosted on the `local` backend, its `pedal` output read by a collecting node:
//!
//! 1. the device path is a regular file the test appends `input_event` records to: presses of the
//!    configured key toggle START / END in order; releases, autorepeats, other keys and other
//!    event types are ignored;
//! 2. the device path is a FIFO (made with `mkfifo`): a record written in pieces (10 bytes, then
//!    the rest) gives one event only once complete and does not shift the records after it, and
//!    a writer that goes away is not a lost device; a device whose reads fail (a directory, as an
//!    unplugged device fails with ENODEV) is counted, the node keeps running and reopens the path
//!    every second, and reads the device once it is back;
//! 3. the script mode presses at the first tick at or after each time, at 100 Hz and at 20 Hz;
//! 4. a missing device names the path (and the node is not opened by `dexflow check`);
//! 5. config errors name the field;
//! 6. steps that publish nothing allocate nothing (reading, decoding, partial records, losing
//!    and reopening a device, waiting for the script), counted with a counting allocator.
//!
//! Hosts are stepped on one thread at chosen tick times, so nothing here waits, and no figure is a
//! wall-clock duration.

mod support;
use support::{edge, iox_config};

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::ffi::CString;
use std::fs::OpenOptions;
use std::io::Write;
use std::os::unix::ffi::OsStrExt;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

use dexflow_kinematics::alloc_count::{CountingAllocator, allocations};
use dexflow_operators::sources::pedal::{
    DEFAULT_KEY, EV_KEY, InputEvent, PedalSource, RECORD_BYTES,
};
use dexflow_runtime::catalog::{Catalog, ConfigError, PathSegment};
use dexflow_runtime::host::{Host, HostError};
use dexflow_runtime::launch::{InputLaunch, NodeLaunch};
use dexflow_runtime::operator::*;
use dexflow_schemas::{CorrectionEvent, correction_kind, correction_target};
use iceoryx2::prelude::*;
use serde_json::json;

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

thread_local! {
    static SEEN: RefCell<Vec<CorrectionEvent>> = const { RefCell::new(Vec::new()) };
}

#[derive(Debug, serde::Deserialize, schemars::JsonSchema)]
struct Empty {}

/// Keeps every event it receives.
struct Collect {
    pedal: QueuedInput<CorrectionEvent>,
}
impl Operator for Collect {
    const KIND: &'static str = "t.collect";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            pedal: p.queued_input("pedal"),
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        SEEN.with(|s| {
            let mut s = s.borrow_mut();
            ctx.for_each(&self.pedal, |m| s.push(*m));
        });
        Ok(Step::Continue)
    }
}

const MS: u64 = 1_000_000;
/// Tick time of the first step.
const T0: u64 = 9_000 * MS;

struct Rig {
    pedal: Host<local::Service, PedalSource>,
    collect: Host<local::Service, Collect>,
    period_ns: u64,
    ticks: u64,
}

fn iceoryx_config(name: &str) -> iceoryx2::config::Config {
    iox_config("dfpedal", name)
}

fn pedal_launch(name: &str, config: serde_json::Value, rate_hz: f64) -> NodeLaunch {
    NodeLaunch {
        operator: PedalSource::KIND.into(),
        config,
        rate_hz: Some(rate_hz),
        outputs: [(
            "pedal".to_string(),
            edge(format!("dexflow/{name}/pedal/pedal")),
        )]
        .into_iter()
        .collect(),
        ..NodeLaunch::new(name, "pedal")
    }
}

fn launch_pedal(
    name: &str,
    config: serde_json::Value,
    rate_hz: f64,
) -> Result<Host<local::Service, PedalSource>, HostError> {
    Host::launch(pedal_launch(name, config, rate_hz), &iceoryx_config(name))
}

/// Pedal (periodic at `rate_hz`) -> collect.
fn rig(name: &str, config: serde_json::Value, rate_hz: f64) -> Rig {
    let pedal = launch_pedal(name, config, rate_hz).unwrap();
    let service = format!("dexflow/{name}/pedal/pedal");
    let collect = Host::launch(
        NodeLaunch {
            operator: "t".into(),
            config: serde_json::Value::Null,
            inputs: [(
                "pedal".to_string(),
                InputLaunch {
                    edge: edge(service.clone()),
                    queue: 16,
                    deadline_ns: None,
                    trigger: true,
                    from: service,
                },
            )]
            .into_iter()
            .collect::<BTreeMap<_, _>>(),
            ..NodeLaunch::new(name, "collect")
        },
        &iceoryx_config(name),
    )
    .unwrap();
    SEEN.with(|s| s.borrow_mut().clear());
    Rig {
        pedal,
        collect,
        period_ns: (1e9 / rate_hz) as u64,
        ticks: 0,
    }
}

impl Rig {
    /// Steps the pedal alone; the allocations its host made.
    fn counted_step(&mut self) -> u64 {
        let t = T0 + self.ticks * self.period_ns;
        self.ticks += 1;
        let before = allocations();
        self.pedal.step_at(t).unwrap();
        allocations() - before
    }

    /// Steps both nodes once; the events published in this step.
    fn tick(&mut self) -> Vec<CorrectionEvent> {
        let t = T0 + self.ticks * self.period_ns;
        self.pedal.step_at(t).unwrap();
        self.collect.step_at(t).unwrap();
        self.ticks += 1;
        let seen = SEEN.with(|s| std::mem::take(&mut *s.borrow_mut()));
        for e in &seen {
            assert_eq!(e.header.capture_ns, t, "stamped with the step time");
        }
        seen
    }
}

fn temp_path(name: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("dexflow_pedal_{}_{name}", std::process::id()));
    let _ = std::fs::remove_file(&p);
    p
}

fn record(kind: u16, code: u16, value: i32) -> [u8; RECORD_BYTES] {
    InputEvent { kind, code, value }.encode(1_700_000_000, 123_456)
}

fn press(code: u16) -> [u8; RECORD_BYTES] {
    record(EV_KEY, code, 1)
}

fn release(code: u16) -> [u8; RECORD_BYTES] {
    record(EV_KEY, code, 0)
}

/// `EV_SYN` / `SYN_REPORT`, which follows every batch of events.
fn syn() -> [u8; RECORD_BYTES] {
    record(0, 0, 0)
}

fn append(path: &Path, bytes: &[u8]) {
    let mut f = OpenOptions::new().append(true).open(path).unwrap();
    f.write_all(bytes).unwrap();
}

fn kinds(events: &[CorrectionEvent]) -> Vec<u32> {
    events.iter().map(|e| e.kind).collect()
}

const START: u32 = correction_kind::START;
const END: u32 = correction_kind::END;
const ALL: u32 = correction_target::LEFT_ARM
    | correction_target::RIGHT_ARM
    | correction_target::LEFT_HAND
    | correction_target::RIGHT_HAND;

#[test]
fn the_record_layout_is_the_kernels() {
    assert_eq!(
        RECORD_BYTES, 24,
        "64-bit Linux: timeval (16), type, code, value"
    );
    let r = record(EV_KEY, 48, 2);
    assert_eq!(&r[16..18], &1u16.to_ne_bytes());
    assert_eq!(&r[18..20], &48u16.to_ne_bytes());
    assert_eq!(&r[20..24], &2i32.to_ne_bytes());
    assert_eq!(&r[..8], &1_700_000_000i64.to_ne_bytes());
}

// ---------------------------------------------------------------------------------------------
// 1. A regular file.

#[test]
fn presses_of_the_key_toggle_start_and_end_and_everything_else_is_ignored() {
    let path = temp_path("file");
    std::fs::write(&path, []).unwrap();
    let mut rig = rig(
        "file",
        json!({ "device": path.to_str().unwrap(), "key": 57 }),
        100.0,
    );
    assert!(rig.tick().is_empty(), "nothing written yet");

    // One press and its release, with the scan code (EV_MSC) and the SYN a keyboard sends.
    let mut bytes = Vec::new();
    for r in [record(4, 4, 0x2c), press(57), syn(), release(57), syn()] {
        bytes.extend_from_slice(&r);
    }
    append(&path, &bytes);
    let e = rig.tick();
    assert_eq!(kinds(&e), [START]);
    assert_eq!(e[0].targets, ALL);
    assert_eq!(e[0].source.as_str(), "pedal");
    assert_eq!(e[0].note.as_str(), "teleop on");
    assert!(rig.pedal.operator().teleop());
    assert!(rig.tick().is_empty());

    // Held down: autorepeats, then the release; other keys; other types with the key's code.
    let mut bytes = Vec::new();
    for r in [
        press(57),
        record(EV_KEY, 57, 2),
        record(EV_KEY, 57, 2),
        release(57),
        press(30),
        release(30),
        press(DEFAULT_KEY),
        record(2, 57, 1),
        record(4, 57, 1),
        syn(),
    ] {
        bytes.extend_from_slice(&r);
    }
    append(&path, &bytes);
    let e = rig.tick();
    assert_eq!(kinds(&e), [END], "one press, the rest ignored");
    assert_eq!(e[0].note.as_str(), "teleop off");

    // Three presses in one read: three toggles, in order.
    let mut bytes = Vec::new();
    for _ in 0..3 {
        bytes.extend_from_slice(&press(57));
        bytes.extend_from_slice(&release(57));
    }
    append(&path, &bytes);
    assert_eq!(kinds(&rig.tick()), [START, END, START]);
    assert_eq!(rig.pedal.operator().presses(), 5);
    assert!(
        rig.pedal.operator().freeze().teleop,
        "what a hot swap keeps"
    );
    // More records than one read takes (its buffer holds 64): 10 presses among 300 records.
    let mut bytes = Vec::new();
    for _ in 0..10 {
        bytes.extend_from_slice(&press(57));
        for _ in 0..14 {
            bytes.extend_from_slice(&record(4, 4, 0x2c));
            bytes.extend_from_slice(&syn());
        }
        bytes.extend_from_slice(&release(57));
    }
    append(&path, &bytes);
    let mut total = Vec::new();
    for _ in 0..3 {
        total.extend(kinds(&rig.tick()));
    }
    assert_eq!(total.len(), 10);
    assert!(total.chunks(2).all(|p| p == [END, START]));
    let reader = rig.pedal.operator().reader().unwrap();
    assert_eq!((reader.lost(), reader.partial_bytes()), (0, 0));
    assert_eq!(rig.pedal.rejected("device_lost"), 0);
    std::fs::remove_file(&path).unwrap();
}

// ---------------------------------------------------------------------------------------------
// 2. A FIFO, written in pieces.

fn mkfifo(path: &Path) {
    let c = CString::new(path.as_os_str().as_bytes()).unwrap();
    // SAFETY: a valid NUL-terminated path.
    let r = unsafe { libc::mkfifo(c.as_ptr(), 0o600) };
    assert_eq!(r, 0, "mkfifo: {}", std::io::Error::last_os_error());
}

#[test]
fn a_record_cut_short_waits_for_its_rest_and_shifts_nothing() {
    let path = temp_path("fifo");
    mkfifo(&path);
    let mut rig = rig(
        "fifo",
        json!({ "device": path.to_str().unwrap(), "targets": ["left_arm", "right_hand"] }),
        100.0,
    );
    assert!(
        rig.tick().is_empty(),
        "no writer yet: nothing, and no error"
    );
    // The node holds the read end, so a non-blocking writer can open.
    let mut w = OpenOptions::new()
        .write(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(&path)
        .unwrap();
    let p = press(DEFAULT_KEY);
    w.write_all(&p[..10]).unwrap();
    assert!(rig.tick().is_empty(), "10 bytes are not an event");
    let reader = rig.pedal.operator().reader().unwrap();
    assert_eq!(reader.partial_bytes(), 10);
    assert!(rig.tick().is_empty());
    // The rest, a release, and another press cut at another place.
    let mut bytes = p[10..].to_vec();
    bytes.extend_from_slice(&release(DEFAULT_KEY));
    bytes.extend_from_slice(&p[..RECORD_BYTES - 1]);
    w.write_all(&bytes).unwrap();
    let e = rig.tick();
    assert_eq!(kinds(&e), [START]);
    assert_eq!(
        e[0].targets,
        correction_target::LEFT_ARM | correction_target::RIGHT_HAND
    );
    assert_eq!(
        rig.pedal.operator().reader().unwrap().partial_bytes(),
        RECORD_BYTES - 1
    );
    // One byte at a time.
    w.write_all(&p[RECORD_BYTES - 1..]).unwrap();
    let mut all = kinds(&rig.tick());
    for r in [release(DEFAULT_KEY), press(DEFAULT_KEY)] {
        for b in r {
            w.write_all(&[b]).unwrap();
            all.extend(kinds(&rig.tick()));
        }
    }
    assert_eq!(all, [END, START], "every record read whole, in order");
    // The writer goes away: end of file, not a lost device; a new writer is read.
    drop(w);
    assert!(rig.tick().is_empty());
    let reader = rig.pedal.operator().reader().unwrap();
    assert!(reader.is_open());
    assert_eq!((reader.lost(), reader.partial_bytes()), (0, 0));
    let mut w = OpenOptions::new()
        .write(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(&path)
        .unwrap();
    w.write_all(&press(DEFAULT_KEY)).unwrap();
    assert_eq!(kinds(&rig.tick()), [END]);
    assert_eq!(rig.pedal.rejected("device_lost"), 0);
    drop(w);
    std::fs::remove_file(&path).unwrap();
}

#[test]
fn a_device_that_fails_is_counted_and_reopened_every_second() {
    // A directory opens but cannot be read (EISDIR): as an unplugged device fails (ENODEV).
    let path = temp_path("gone");
    let _ = std::fs::remove_dir(&path);
    std::fs::create_dir(&path).unwrap();
    let mut rig = rig("gone", json!({ "device": path.to_str().unwrap() }), 100.0);
    for _ in 0..250 {
        assert!(rig.tick().is_empty());
    }
    // Lost at ticks 0, 100 and 200 (each reopening fails on the first read again).
    assert_eq!(rig.pedal.rejected("device_lost"), 3);
    let reader = rig.pedal.operator().reader().unwrap();
    assert_eq!((reader.lost(), reader.reopened()), (3, 2));
    // The device comes back, with a press waiting: read at the next try, tick 300.
    std::fs::remove_dir(&path).unwrap();
    std::fs::write(&path, press(DEFAULT_KEY)).unwrap();
    let mut got = Vec::new();
    for k in 250..320u64 {
        for e in rig.tick() {
            got.push((k, e.kind));
        }
    }
    assert_eq!(got, [(300, START)]);
    let reader = rig.pedal.operator().reader().unwrap();
    assert!(reader.is_open());
    assert_eq!((reader.lost(), reader.reopened()), (3, 3));
    assert_eq!(rig.pedal.rejected("device_lost"), 3);
    std::fs::remove_file(&path).unwrap();
}

#[test]
fn steps_without_a_press_allocate_nothing() {
    // Reads of records that are not presses, partial records, end of file.
    let path = temp_path("alloc");
    std::fs::write(&path, []).unwrap();
    let mut file = rig("alloc", json!({ "device": path.to_str().unwrap() }), 100.0);
    file.tick();
    let mut made = 0;
    for k in 0..50 {
        let mut bytes = Vec::new();
        for r in [release(DEFAULT_KEY), record(EV_KEY, DEFAULT_KEY, 2), syn()] {
            bytes.extend_from_slice(&r);
        }
        // Cut anywhere: the node holds the first piece until the second comes.
        let cut = (k * 7) % bytes.len();
        append(&path, &bytes[..cut]);
        made += file.counted_step();
        append(&path, &bytes[cut..]);
        made += file.counted_step();
    }
    assert_eq!(made, 0, "reading and decoding");
    assert_eq!(file.pedal.operator().presses(), 0);
    assert_eq!(file.pedal.operator().reader().unwrap().partial_bytes(), 0);
    std::fs::remove_file(&path).unwrap();
    // Losing a device and trying to reopen it.
    let dir = temp_path("alloc_dir");
    let _ = std::fs::remove_dir(&dir);
    std::fs::create_dir(&dir).unwrap();
    let mut lost = rig(
        "allocdir",
        json!({ "device": dir.to_str().unwrap() }),
        100.0,
    );
    let made: u64 = (0..250).map(|_| lost.counted_step()).sum();
    assert_eq!(lost.pedal.rejected("device_lost"), 3);
    assert_eq!(made, 0, "losing and reopening");
    std::fs::remove_dir(&dir).unwrap();
    // The script between its presses.
    let mut script = rig("allocscript", json!({ "script": [10.0] }), 100.0);
    script.tick();
    let made: u64 = (0..100).map(|_| script.counted_step()).sum();
    assert_eq!(made, 0, "waiting for the script");
}

// ---------------------------------------------------------------------------------------------
// 3. Script.

#[test]
fn the_script_presses_at_the_first_tick_at_or_after_each_time() {
    // Times in any order; two at once toggle twice.
    let script = json!({ "script": [2.0, 0.0, 0.5, 1.234, 0.5] });
    for (rate, ticks) in [
        (100.0, [0u64, 50, 50, 124, 200]),
        (20.0, [0u64, 10, 10, 25, 40]),
    ] {
        let mut rig = rig(&format!("script{}", rate as u32), script.clone(), rate);
        let mut got = Vec::new();
        for k in 0..(3.0 * rate) as u64 {
            for e in rig.tick() {
                assert_eq!(e.source.as_str(), "script");
                assert_eq!(e.targets, ALL);
                got.push((k, e.kind));
            }
        }
        let want: Vec<(u64, u32)> = ticks
            .iter()
            .zip([START, END, START, END, START])
            .map(|(k, kind)| (*k, kind))
            .collect();
        assert_eq!(got, want, "at {rate} Hz");
        assert!(rig.pedal.operator().teleop());
        assert!(rig.pedal.operator().reader().is_none());
    }
}

// ---------------------------------------------------------------------------------------------
// 4. Devices that do not open.

#[test]
fn a_missing_device_names_the_path() {
    let path = temp_path("missing");
    let config = json!({ "device": path.to_str().unwrap() });
    // `dexflow check` does not open the device.
    assert!(dexflow_runtime::host::describe::<PedalSource>(&config).is_ok());
    let e = launch_pedal("missing", config, 100.0).expect_err("a missing device");
    let msg = e.to_string();
    println!("{msg}");
    assert!(msg.contains(path.to_str().unwrap()), "{msg}");
    assert!(msg.contains("No such file"), "the OS error: {msg}");

    // Without the permission (not testable as root, who has every permission).
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        let locked = temp_path("locked");
        std::fs::write(&locked, []).unwrap();
        std::fs::set_permissions(&locked, std::os::unix::fs::PermissionsExt::from_mode(0o000))
            .unwrap();
        let e = launch_pedal(
            "locked",
            json!({ "device": locked.to_str().unwrap() }),
            100.0,
        )
        .expect_err("no permission");
        let msg = e.to_string();
        assert!(msg.contains(locked.to_str().unwrap()), "{msg}");
        assert!(msg.contains("`input` group"), "{msg}");
        std::fs::remove_file(&locked).unwrap();
    }
}

// ---------------------------------------------------------------------------------------------
// 5. Config errors.

fn refused(config: serde_json::Value) -> ConfigError {
    let direct = dexflow_runtime::host::describe::<PedalSource>(&config)
        .expect_err(&format!("{config} was accepted"));
    let catalog = dexflow_operators::Builtins
        .describe("source.pedal", &config)
        .expect("the catalog knows source.pedal")
        .expect_err("the catalog refuses it too");
    assert_eq!(direct, catalog);
    println!("{config}\n  -> {:?}: {}", direct.path, direct.message);
    direct
}

fn key(k: &str) -> PathSegment {
    PathSegment::Key(k.to_owned())
}

#[test]
fn config_errors_name_the_field() {
    let d = dexflow_runtime::host::describe::<PedalSource>(&json!({ "script": [] })).unwrap();
    assert!(d.inputs.is_empty());
    assert_eq!(d.outputs.len(), 1);
    assert_eq!(d.outputs[0].name, "pedal");
    assert_eq!(d.outputs[0].type_name, "dexflow.CorrectionEvent.v1");
    assert!(dexflow_operators::kinds().contains(&"source.pedal"));

    // Neither or both of device and script: the error names both.
    for config in [
        json!({}),
        json!({ "device": "/dev/input/event3", "script": [1.0] }),
    ] {
        let e = refused(config);
        assert!(e.path.is_empty(), "{e:?}");
        assert!(
            e.message.contains("`device`") && e.message.contains("`script`"),
            "{e:?}"
        );
    }
    let script = |extra: serde_json::Value| {
        let mut c = json!({ "script": [1.0] });
        for (k, v) in extra.as_object().unwrap() {
            c[k] = v.clone();
        }
        c
    };
    for (field, bad) in [
        ("key", json!(0)),
        ("key", json!(800)),
        ("key", json!(70000)),
        ("key", json!("KEY_B")),
        ("targets", json!([])),
        ("targets", json!("all")),
    ] {
        let e = refused(script(json!({ field: bad })));
        assert_eq!(e.path, vec![key(field)], "{e:?}");
    }
    let e = refused(script(json!({ "targets": ["left_arm", "left_foot"] })));
    assert_eq!(e.path, vec![key("targets"), PathSegment::Index(1)], "{e:?}");
    for bad in [json!([1.0, -0.5]), json!([1.0, 1e12])] {
        let e = refused(json!({ "script": bad }));
        assert_eq!(e.path, vec![key("script"), PathSegment::Index(1)], "{e:?}");
    }
    let e = refused(json!({ "device": "" }));
    assert_eq!(e.path, vec![key("device")], "{e:?}");
    let e = refused(json!({ "script": [], "rate": 5 }));
    assert!(e.message.contains("rate"), "{e:?}");
    // A key as a number of any valid code, and a subset of targets.
    let ok = json!({ "device": "/dev/input/event3", "key": 767, "targets": ["right_hand"] });
    assert!(dexflow_runtime::host::describe::<PedalSource>(&ok).is_ok());
}
