//! The entry point of a node process, for built-in operators (`dexflow node`) and for operators in
//! their own crate:
//!
//! ```no_run
//! # use dexflow_runtime::operator::*;
//! # struct MyOperator;
//! # impl Operator for MyOperator {
//! #     const KIND: &'static str = "my.operator";
//! #     type Config = (); type State = ();
//! #     fn new(_: (), _: &mut PortDecl) -> Result<Self, InitError> { Ok(MyOperator) }
//! #     fn step(&mut self, _: &mut Ctx<'_>) -> Result<Step, StepError> { Ok(Step::Continue) }
//! # }
//! fn main() {
//!     dexflow_runtime::node_main::node_main::<MyOperator>()
//! }
//! ```

use core::sync::atomic::{AtomicBool, Ordering};
use std::io::Read;

use iceoryx2::prelude::*;

use crate::catalog::{DESCRIBE_FLAG, DescribeAnswer};
use crate::host::{Host, RunEnd, StandbyEnd, describe};
use crate::launch::{LAUNCH_ENV, NodeLaunch, PREFIX_ENV};
use crate::operator::Operator;
use crate::rt::{self, RtRequest};

/// Set by SIGINT / SIGTERM; hosts stop at their next tick boundary.
pub static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

/// Routes SIGINT and SIGTERM to [`STOP`].
pub fn install_stop_handlers() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        let mut sa: libc::sigaction = core::mem::zeroed();
        sa.sa_sigaction = on_signal as *const () as usize;
        libc::sigemptyset(&mut sa.sa_mask);
        libc::sigaction(libc::SIGINT, &sa, core::ptr::null_mut());
        libc::sigaction(libc::SIGTERM, &sa, core::ptr::null_mut());
    }
}

/// The iceoryx2 configuration of this run: the global one, with the prefix from
/// [`PREFIX_ENV`] when set (isolates concurrent graphs and tests).
pub fn iceoryx_config() -> iceoryx2::config::Config {
    let mut config = iceoryx2::config::Config::global_config().clone();
    if let Ok(prefix) = std::env::var(PREFIX_ENV)
        && let Ok(p) = FileName::new(prefix.as_bytes())
    {
        config.global.prefix = p;
    }
    config
}

/// iceoryx2 keeps a 16-byte node counter per domain (`<prefix>...global_mgmt` in /dev/shm) that
/// outlives every node. It may only go when no node of the domain is alive; the supervisor checks
/// that after its own node is gone, so a graph run leaves /dev/shm as it found it.
pub fn remove_domain_counter_if_unused(config: &iceoryx2::config::Config) {
    let mut others = false;
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Alive(_) | NodeState::Inaccessible(_) | NodeState::Undefined(_) = state {
            others = true;
        }
        CallbackProgression::Continue
    });
    if !others {
        // SAFETY: no other node of this domain is alive (checked just above).
        let _ = unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(config) };
    }
}

/// Keeps iceoryx2 quiet unless asked (`IOX2_LOG_LEVEL`).
pub fn quiet_iceoryx() {
    set_log_level_from_env_or(LogLevel::Error);
}

/// The config a describe request sends on stdin (JSON; nothing: no config).
pub fn describe_config_from_stdin() -> Result<serde_json::Value, String> {
    let mut text = String::new();
    let _ = std::io::stdin().read_to_string(&mut text);
    if text.trim().is_empty() {
        return Ok(serde_json::Value::Null);
    }
    serde_json::from_str(&text).map_err(|e| format!("config on stdin is not JSON: {e}"))
}

/// Answers `--dexflow-describe` (config JSON on stdin) for operator `O`.
pub fn answer_describe<O: Operator>() -> i32 {
    let config = match describe_config_from_stdin() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("{e}");
            return 2;
        }
    };
    let answer = match describe::<O>(&config) {
        Ok(d) => DescribeAnswer::Ok(d),
        Err(e) => DescribeAnswer::ConfigError(e),
    };
    println!("{}", serde_json::to_string(&answer).unwrap_or_default());
    0
}

/// Runs one node of operator `O` in this process until stopped. Returns the exit code.
///
/// A hot-swap replacement ([`NodeLaunch::swap`]) first waits in standby ([`Host::stand_by`]);
/// its priority and CPU affinity are applied only when it takes over, so while it loads it
/// cannot starve the node it replaces. Memory is locked before, as that may take a while.
pub fn run_node<O: Operator>(launch: NodeLaunch) -> i32 {
    install_stop_handlers();
    quiet_iceoryx();
    let who = format!("{}/{}", launch.graph, launch.node);
    let standby = launch.swap.is_some();
    let req = RtRequest {
        priority: launch.rt.priority,
        cpu: launch.rt.cpu,
        lock_memory: launch.rt.lock_memory,
    };
    let apply = |req: &RtRequest| {
        let asked = req.priority.is_some() || req.cpu.is_some() || req.lock_memory;
        let report = asked.then(|| rt::apply(req));
        if let Some(r) = &report {
            eprintln!("{who}: real-time settings:\n{r}");
        }
        report
    };
    let mut report = if standby {
        apply(&RtRequest {
            priority: None,
            cpu: None,
            lock_memory: req.lock_memory,
        })
    } else {
        apply(&req)
    };
    let config = iceoryx_config();
    let mut host = match Host::<ipc::Service, O>::launch(launch, &config) {
        Ok(h) => h,
        Err(e) => {
            eprintln!("error: {e}");
            return 2;
        }
    };
    if standby {
        match host.stand_by(&STOP) {
            Ok(StandbyEnd::Go) => {
                if req.priority.is_some() || req.cpu.is_some() {
                    report = apply(&RtRequest {
                        lock_memory: false,
                        ..req
                    });
                }
            }
            Ok(StandbyEnd::Stopped) => return 0,
            Ok(StandbyEnd::Aborted(why)) => {
                eprintln!("{who}: hot swap not taken over: {why}");
                return 3;
            }
            Err(e) => {
                eprintln!("error: {e}");
                return 2;
            }
        }
    }
    if let Some(r) = &report {
        host.set_rt_applied(r.all_applied());
    }
    match host.run(&STOP) {
        Ok(RunEnd::Stopped) | Ok(RunEnd::Done) => 0,
        Ok(RunEnd::SwappedOut) => {
            eprintln!("{who}: handed over to its replacement; exiting");
            0
        }
        Err(e) => {
            eprintln!("error: {e}");
            1
        }
    }
}

/// `main` of an operator executable: answers the checker's describe request, or runs the node
/// described by [`LAUNCH_ENV`] (set by `dexflow run`).
pub fn node_main<O: Operator>() -> ! {
    let args: Vec<String> = std::env::args().collect();
    if args.iter().any(|a| a == DESCRIBE_FLAG) {
        std::process::exit(answer_describe::<O>());
    }
    let launch = match std::env::var(LAUNCH_ENV) {
        Ok(text) => match serde_json::from_str::<NodeLaunch>(&text) {
            Ok(l) => l,
            Err(e) => {
                eprintln!("error: {LAUNCH_ENV} is not a node launch description: {e}");
                std::process::exit(2);
            }
        },
        Err(_) => {
            eprintln!(
                "error: `{}` is a dexflow operator ({}); it is started by `dexflow run GRAPH`, which sets {LAUNCH_ENV}",
                args.first().map(String::as_str).unwrap_or("?"),
                O::KIND
            );
            std::process::exit(2);
        }
    };
    std::process::exit(run_node::<O>(launch))
}
