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
use crate::host::{Host, RunEnd, describe};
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

/// Answers `--dexflow-describe` (config JSON on stdin) for operator `O`.
pub fn answer_describe<O: Operator>() -> i32 {
    let mut text = String::new();
    let _ = std::io::stdin().read_to_string(&mut text);
    let config: serde_json::Value = if text.trim().is_empty() {
        serde_json::Value::Null
    } else {
        match serde_json::from_str(&text) {
            Ok(v) => v,
            Err(e) => {
                eprintln!("config on stdin is not JSON: {e}");
                return 2;
            }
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
pub fn run_node<O: Operator>(launch: NodeLaunch) -> i32 {
    install_stop_handlers();
    quiet_iceoryx();
    let who = format!("{}/{}", launch.graph, launch.node);
    let req = RtRequest {
        priority: launch.rt.priority,
        cpu: launch.rt.cpu,
        lock_memory: launch.rt.lock_memory,
    };
    let asked = req.priority.is_some() || req.cpu.is_some() || req.lock_memory;
    let report = asked.then(|| rt::apply(&req));
    if let Some(r) = &report {
        eprintln!("{who}: real-time settings:\n{r}");
    }
    let config = iceoryx_config();
    let mut host = match Host::<ipc::Service, O>::launch(launch, &config) {
        Ok(h) => h,
        Err(e) => {
            eprintln!("error: {e}");
            return 2;
        }
    };
    if let Some(r) = &report {
        host.set_rt_applied(r.all_applied());
    }
    match host.run(&STOP) {
        Ok(RunEnd::Stopped) | Ok(RunEnd::Done) => 0,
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
