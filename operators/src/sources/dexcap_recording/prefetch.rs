//! The prefetch workers: threads that decode the frames ahead of the step into small rings of
//! preallocated slots.
//!
//! With `n` decode threads, worker `j` decodes playback positions `j, j + n, j + 2n, ...` into its
//! own lane, and the step takes the lanes in turn, so frames come out in order however the
//! workers' speeds vary. A lane is two bounded channels of boxed slots: `ready` (worker -> step:
//! decoded frames, skipped-frame markers, the end) and `free` (step -> worker: slots to refill).
//! Only workers ever wait, and never inside a channel: they poll with `try_*` and park, and the
//! step unparks a worker after handing its slot back. So the step's `try_recv` / `try_send` find no
//! waiter to wake and take no lock, and nothing in the step allocates (the slots and the channels'
//! buffers exist before the first step).

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::thread::{JoinHandle, Thread};
use std::time::{Duration, Instant};

use super::files::{Frame, FrameDir, FrameFiles, ReadError, read_frame};

/// How long a worker sleeps when it has nothing to do and nobody woke it.
const IDLE: Duration = Duration::from_millis(20);
/// Skipped-frame messages kept for housekeeping and tests.
const MAX_MESSAGES: usize = 1000;

/// What the step receives, in frame order.
#[derive(Debug)]
pub(super) enum Ready {
    /// A decoded frame.
    Frame(Box<Frame>),
    /// A frame that could not be read (its message is in [`Prefetch::messages`]); the slot comes
    /// back unused.
    Skipped(Box<Frame>),
    /// The last frame has been handed out (not in loop mode).
    End,
}

/// What the workers play.
#[derive(Debug, Clone)]
pub(super) struct Plan {
    pub frames: Vec<FrameDir>,
    pub files: FrameFiles,
    pub width: u32,
    pub height: u32,
    pub looping: bool,
}

/// One worker and its ring.
#[derive(Debug)]
struct Lane {
    ready: Receiver<Ready>,
    free: SyncSender<Box<Frame>>,
    thread: Thread,
    worker: Option<JoinHandle<()>>,
}

/// The step's side of the workers.
#[derive(Debug)]
pub(super) struct Prefetch {
    lanes: Vec<Lane>,
    /// The lane holding the next frame.
    next: usize,
    stop: Arc<AtomicBool>,
    /// Frames (decoded or skipped) the workers have handed over; only `start` reads it.
    produced: Arc<AtomicU64>,
    /// Free slots at the start: what the workers can decode ahead.
    ahead: u64,
    /// Why frames were skipped, one line each (first pass only in loop mode).
    pub messages: Arc<Mutex<Vec<String>>>,
}

/// Reads a frame, turning a decoder panic (a malformed file can trip one) into an error.
pub(super) fn read_guarded(plan: &Plan, f: &FrameDir, slot: &mut Frame) -> Result<(), ReadError> {
    match catch_unwind(AssertUnwindSafe(|| {
        read_frame(f, &plan.files, plan.width, plan.height, slot)
    })) {
        Ok(r) => r,
        Err(_) => Err(ReadError {
            path: f.dir.clone(),
            lines: None,
            what: "a decoder panicked on a file of this frame (corrupt image?)".into(),
        }),
    }
}

impl Prefetch {
    /// Starts `threads` workers with `slots` frame slots each. `first` is the already decoded
    /// first frame of `plan` (it takes one of the first lane's slots).
    pub fn start(
        plan: Plan,
        first: Box<Frame>,
        threads: usize,
        slots: usize,
    ) -> std::io::Result<Self> {
        let plan = Arc::new(plan);
        let mut p = Self {
            lanes: Vec::with_capacity(threads),
            next: 0,
            stop: Arc::new(AtomicBool::new(false)),
            produced: Arc::new(AtomicU64::new(0)),
            ahead: 0,
            messages: Arc::new(Mutex::new(Vec::new())),
        };
        let mut first = Some(first);
        for lane in 0..threads {
            // Every message but `End` holds a slot, so `slots + 1` never fills up.
            let (ready_tx, ready) = sync_channel(slots + 1);
            let (free, free_rx) = sync_channel(slots);
            let mut empty = slots;
            if let Some(f) = first.take() {
                ready_tx
                    .try_send(Ready::Frame(f))
                    .expect("a fresh channel has room");
                empty -= 1;
            }
            p.ahead += empty as u64;
            for _ in 0..empty {
                free.try_send(Frame::with_size(plan.width, plan.height))
                    .expect("the free channel holds every slot");
            }
            let worker = {
                let plan = Arc::clone(&plan);
                let shared = Shared {
                    stop: Arc::clone(&p.stop),
                    produced: Arc::clone(&p.produced),
                    messages: Arc::clone(&p.messages),
                };
                // Lane 0 already holds position 0.
                let start = if lane == 0 { threads } else { lane };
                std::thread::Builder::new()
                    .name(format!("dexcap-decode-{lane}"))
                    .spawn(move || run(&plan, start, threads, ready_tx, free_rx, &shared))?
            };
            p.lanes.push(Lane {
                ready,
                free,
                thread: worker.thread().clone(),
                worker: Some(worker),
            });
        }
        Ok(p)
    }

    /// Waits until the workers have filled every slot (or reached the end of the recording), at
    /// most `timeout`: playback then starts with frames in hand. Not for the step.
    pub fn wait_filled(&self, frames: usize, timeout: Duration) {
        let target = self.ahead.min(frames.saturating_sub(1) as u64);
        let start = Instant::now();
        while self.produced.load(Ordering::SeqCst) < target && start.elapsed() < timeout {
            if self
                .lanes
                .iter()
                .any(|l| l.worker.as_ref().is_none_or(|w| w.is_finished()))
            {
                return;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// The next message in frame order if it is ready, with the lane it came from;
    /// `Err(Disconnected)` if that lane's worker is gone.
    pub fn try_next(&mut self) -> Result<(usize, Ready), TryRecvError> {
        let lane = self.next;
        let msg = self.lanes[lane].ready.try_recv()?;
        self.next = (lane + 1) % self.lanes.len();
        Ok((lane, msg))
    }

    /// Hands a slot back to the worker of `lane` and wakes it.
    pub fn recycle(&self, lane: usize, slot: Box<Frame>) {
        let l = &self.lanes[lane];
        // The channel has room for every slot of the lane, so this fails only when the worker
        // is gone, and then the slot is simply dropped.
        let _ = l.free.try_send(slot);
        l.thread.unpark();
    }
}

impl Drop for Prefetch {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        for l in &self.lanes {
            l.thread.unpark();
        }
        for l in &mut self.lanes {
            if let Some(w) = l.worker.take() {
                let _ = w.join();
            }
        }
    }
}

/// What a worker shares with the step's side.
struct Shared {
    stop: Arc<AtomicBool>,
    produced: Arc<AtomicU64>,
    messages: Arc<Mutex<Vec<String>>>,
}

/// Worker body: decodes playback positions `start, start + step, ...`.
fn run(
    plan: &Plan,
    start: usize,
    step: usize,
    ready: SyncSender<Ready>,
    free: Receiver<Box<Frame>>,
    shared: &Shared,
) {
    let stop = &*shared.stop;
    let n = plan.frames.len();
    let mut pos = start;
    loop {
        if pos >= n && !plan.looping {
            send(&ready, Ready::End, stop);
            return;
        }
        let mut slot = loop {
            match free.try_recv() {
                Ok(s) => break s,
                Err(TryRecvError::Empty) => {
                    if stop.load(Ordering::SeqCst) {
                        return;
                    }
                    std::thread::park_timeout(IDLE);
                }
                Err(TryRecvError::Disconnected) => return,
            }
        };
        let f = &plan.frames[pos % n];
        let msg = match read_guarded(plan, f, &mut slot) {
            Ok(()) => Ready::Frame(slot),
            Err(e) => {
                if pos < n
                    && let Ok(mut m) = shared.messages.lock()
                    && m.len() < MAX_MESSAGES
                {
                    m.push(format!("frame_{} skipped: {e}", f.index));
                }
                slot.index = f.index;
                Ready::Skipped(slot)
            }
        };
        if !send(&ready, msg, stop) {
            return;
        }
        shared.produced.fetch_add(1, Ordering::SeqCst);
        pos += step;
    }
}

/// Hands `msg` to the step; false when the step side is gone or stopping.
fn send(ready: &SyncSender<Ready>, mut msg: Ready, stop: &AtomicBool) -> bool {
    loop {
        match ready.try_send(msg) {
            Ok(()) => return true,
            Err(TrySendError::Full(m)) => {
                if stop.load(Ordering::SeqCst) {
                    return false;
                }
                msg = m;
                std::thread::park_timeout(IDLE);
            }
            Err(TrySendError::Disconnected(_)) => return false,
        }
    }
}
