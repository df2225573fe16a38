//! Load beside a benchmarked graph (`--stress cpu|memory|io`): worker processes at normal
//! priority that compete with the graph's nodes the way a busy NUC or workstation does. Each
//! worker is this executable started again with [`WORKER_ENV`] set; it dies with its parent.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};

use anyhow::{Context, Result};

/// Set in a worker process: `KIND` or `KIND:DIR` (io workers write in `DIR`).
pub const WORKER_ENV: &str = "DEXFLOW_STRESS_WORKER";

/// A kind of load.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Kind {
    /// One busy loop per CPU.
    Cpu,
    /// One worker per CPU streaming through 256 MiB and giving pages back and faulting them in
    /// again: memory bandwidth, cache and TLB pressure, page faults.
    Memory,
    /// Two workers writing 4 MiB blocks and calling fsync every 64 MiB.
    Io,
}

impl Kind {
    /// The word used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Cpu => "cpu",
            Kind::Memory => "memory",
            Kind::Io => "io",
        }
    }
}

/// Running workers; dropping this kills and reaps them and removes the io workers' files.
#[derive(Debug)]
pub struct Stress {
    workers: Vec<Child>,
    dir: Option<PathBuf>,
}

impl Stress {
    /// Starts the workers of `kind`, io workers writing under `dir`.
    pub fn start(exe: &Path, kind: Kind, dir: &Path) -> Result<Self> {
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        let (count, arg, io_dir) = match kind {
            Kind::Cpu => (cpus, "cpu".to_owned(), None),
            Kind::Memory => (cpus, "memory".to_owned(), None),
            Kind::Io => {
                let d = dir.join(format!("stress-io-{}", std::process::id()));
                std::fs::create_dir_all(&d)
                    .with_context(|| format!("cannot create {}", d.display()))?;
                (2, format!("io:{}", d.display()), Some(d))
            }
        };
        let mut s = Stress {
            workers: Vec::new(),
            dir: io_dir,
        };
        for _ in 0..count {
            let child = Command::new(exe)
                .env(WORKER_ENV, &arg)
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::inherit())
                .spawn()
                .with_context(|| format!("cannot start a {} stress worker", kind.name()))?;
            s.workers.push(child);
        }
        Ok(s)
    }

    /// Workers started.
    pub fn workers(&self) -> usize {
        self.workers.len()
    }
}

impl Drop for Stress {
    fn drop(&mut self) {
        for w in &mut self.workers {
            let _ = w.kill();
            let _ = w.wait();
        }
        if let Some(d) = &self.dir {
            let _ = std::fs::remove_dir_all(d);
        }
    }
}

/// A worker's main: runs its load until killed (or until its parent dies).
pub fn worker_main(spec: &str) -> ExitCode {
    // SAFETY: plain syscall; a worker must not outlive the benchmark that started it.
    unsafe {
        libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
    }
    let (kind, dir) = spec.split_once(':').unwrap_or((spec, ""));
    match kind {
        "cpu" => cpu(),
        "memory" => memory(),
        "io" => {
            if let Err(e) = io(Path::new(dir)) {
                eprintln!("stress io worker: {e:#}");
                return ExitCode::from(1);
            }
            ExitCode::SUCCESS
        }
        other => {
            eprintln!("unknown stress kind `{other}` in {WORKER_ENV}");
            ExitCode::from(2)
        }
    }
}

fn cpu() -> ! {
    let mut x = 0x9E37_79B9_7F4A_7C15u64;
    loop {
        // A dependent chain the compiler cannot fold away.
        for _ in 0..1_000_000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
        }
        std::hint::black_box(x);
    }
}

fn memory() -> ! {
    const BYTES: usize = 256 << 20;
    let mut round = 0u8;
    loop {
        // A fresh buffer each round: the kernel must find, zero and map 65536 pages again.
        let mut buffer = vec![0u8; BYTES];
        for _ in 0..4 {
            round = round.wrapping_add(1);
            for i in (0..BYTES).step_by(64) {
                buffer[i] = buffer[i].wrapping_add(round);
            }
            std::hint::black_box(&buffer);
        }
        drop(buffer);
    }
}

fn io(dir: &Path) -> Result<()> {
    use std::io::{Seek, Write};
    let path = dir.join(format!("worker-{}.bin", std::process::id()));
    let mut file = std::fs::File::create(&path)
        .with_context(|| format!("cannot create {}", path.display()))?;
    let block: Vec<u8> = (0..4 << 20).map(|i| (i * 31 % 251) as u8).collect();
    let mut written = 0u64;
    loop {
        file.write_all(&block)
            .with_context(|| format!("cannot write {}", path.display()))?;
        written += block.len() as u64;
        if written.is_multiple_of(64 << 20) {
            file.sync_all()
                .with_context(|| format!("cannot sync {}", path.display()))?;
        }
        // Stay within 1 GiB of disk.
        if written >= 1 << 30 {
            file.set_len(0)?;
            file.rewind()?;
            written = 0;
        }
    }
}
