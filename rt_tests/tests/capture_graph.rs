//! `graphs/dexcap_capture.yaml` end to end as real processes: every stream arrives, its capture
//! stamps lie on its schedule's grid to the nanosecond, and its rate (measured from the stamps by
//! `dexflow hz` while the graph runs) is printed and never above its schedule.

use std::time::Duration;

use dexflow_rt_tests::*;

const LONG: Duration = Duration::from_secs(120);

#[test]
fn every_stream_of_the_capture_graph_arrives_at_its_rate() {
    let p = prefix("capture");
    let run = Running::start(&p, "graphs/dexcap_capture.yaml", &[]);
    wait_for(LONG, "all nodes running", || {
        ps(&p, "dexcap-capture").filter(|r| r.len() == 3 && r.iter().all(|n| n.2 == "running"))
    });
    // (stream, nominal rate, the schedule its capture stamps lie on). The rig stamps every
    // sample with its 60 Hz tick; the resampler's poses and skew carry its 20 Hz grid times; its
    // gloves and frames, and the clouds, keep the rig's stamps of the samples they came from.
    let streams = [
        ("rig/chest", 60.0, 60.0),
        ("rig/left_wrist", 60.0, 60.0),
        ("rig/right_hand", 60.0, 60.0),
        ("rig/rgbd", 60.0, 60.0),
        ("down/chest", 20.0, 20.0),
        ("down/left_hand", 20.0, 60.0),
        ("down/rgbd", 20.0, 60.0),
        ("down/skew", 20.0, 20.0),
        ("cloud/points", 20.0, 60.0),
    ];
    // Children are killed if the test fails half-way (an `echo` would wait on a stopped stream).
    struct Reaped(Option<std::process::Child>);
    impl Drop for Reaped {
        fn drop(&mut self) {
            if let Some(mut c) = self.0.take() {
                let _ = c.kill();
                let _ = c.wait();
            }
        }
    }
    let spawn = |args: &[&str]| {
        std::process::Command::new(dexflow())
            .args(args)
            .current_dir(workspace())
            .env("DEXFLOW_IOX_PREFIX", &p)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .map(|c| Reaped(Some(c)))
            .unwrap()
    };
    // Measure all streams at once (each command is one more subscriber of its stream).
    let rates: Vec<_> = streams
        .iter()
        .map(|(t, _, _)| spawn(&["hz", t, "--graph", "dexcap-capture", "--for", "4s"]))
        .collect();
    let echoes: Vec<_> = streams
        .iter()
        .map(|(t, _, _)| spawn(&["echo", t, "--graph", "dexcap-capture", "-n", "12"]))
        .collect();
    let mut report = String::new();
    let mut all = Vec::new();
    for (((topic, nominal, grid), mut hz), mut echo) in streams.iter().zip(rates).zip(echoes) {
        let out = wait_output(hz.0.take().unwrap(), LONG);
        let t = String::from_utf8_lossy(&out.stdout).to_string();
        let hz: f64 = t
            .split_whitespace()
            .nth(1)
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("{topic}: {}", text(&out)));
        let out = wait_output(echo.0.take().unwrap(), LONG);
        let stamps: Vec<u64> = String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter_map(|l| {
                l.split("capture_ns: ")
                    .nth(1)?
                    .split(|c: char| !c.is_ascii_digit())
                    .next()?
                    .parse()
                    .ok()
            })
            .collect();
        assert!(
            stamps.len() >= 10,
            "{topic}: {} samples echoed\n{}",
            stamps.len(),
            text(&out)
        );
        all.push((*topic, *nominal, *grid, hz, stamps));
    }
    // Absolute-time schedules put every stamp a whole number of periods (to the nanosecond:
    // ticks are start + floor(k * 1e9 / rate)) from any other stamp of the same schedule. The
    // references: the rig's stamps (60 Hz) and the resampler's skew stamps (its 20 Hz grid).
    let reference = |name: &str| all.iter().find(|s| s.0 == name).map(|s| s.4[0]).unwrap();
    let (rig0, grid0) = (reference("rig/chest"), reference("down/skew"));
    let on = |stamp: u64, origin: u64, rate: f64| {
        let period = 1e9 / rate;
        let d = stamp as f64 - origin as f64;
        (d - (d / period).round() * period).abs() <= 1.0
    };
    for (topic, nominal, grid, hz, stamps) in &all {
        for &stamp in stamps {
            let ok = if *grid == 20.0 {
                // Resampled poses are interpolated to the grid time, or (when no sample brackets
                // it) are the nearest rig sample with its own stamp.
                on(stamp, grid0, 20.0) || (*topic != "down/skew" && on(stamp, rig0, 60.0))
            } else {
                on(stamp, rig0, 60.0)
            };
            assert!(
                ok,
                "{topic}: stamp {stamp} is on no schedule (rig {rig0}, grid {grid0})"
            );
        }
        let interpolated = stamps.iter().filter(|&&s| on(s, grid0, 20.0)).count();
        report.push_str(&format!(
            "{topic}: {hz:.1} Hz (nominal {nominal}); {} stamps on schedule, {interpolated} on the 20 Hz grid\n",
            stamps.len()
        ));
        // Speed depends on the machine's load, so only the upper bound is asserted: never faster
        // than its schedule. The rate figures are printed for the record.
        assert!(
            *hz > 0.0 && *hz <= nominal * 1.1,
            "{topic}: {hz} Hz against {nominal} Hz\n{report}"
        );
    }
    println!("{report}");
    let out = run.interrupt(LONG);
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(leftovers(&p), Vec::<String>::new());
}
