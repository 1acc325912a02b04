//! A small fork-join pool for the vector environment.
//!
//! Why not rayon: a vector-env step is short (about 0.1 ms per env) and comes every few hundred microseconds, and
//! on the virtual machines this runs on, waking a parked thread costs an inter-processor interrupt that took a large
//! share of each step (rayon's 2-thread vector env reached 1.35-1.5x one thread; independent threads 1.75x).
//! Workers here spin for a while after each job, so back-to-back steps find them awake, and park on a condvar
//! when the caller is busy for longer (for example in a network update), so they do not steal its cores.
//! The calling thread takes part in every job. Each thread owns a contiguous share of the indices, so an
//! environment is stepped on the same core step after step and its data stays in that core's cache; a thread that
//! runs out of its own share takes what is left of the others'. Each result lands in the slot of its index, so
//! what a job computes never depends on the number of threads.
use std::cell::UnsafeCell;
use std::mem::MaybeUninit;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering::*};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long an idle worker spins before parking.
const SPIN_FOR: Duration = Duration::from_millis(2);

type Job = *const (dyn Fn(usize) + Sync + 'static);

struct Shared {
    epoch: AtomicU64,
    /// The current job; written by the caller before `epoch` is bumped, read by workers after they see the bump.
    job: UnsafeCell<Option<Job>>,
    n: AtomicUsize,
    /// Next unclaimed index of each thread's share (thread 0 is the caller).
    next: Box<[AtomicUsize]>,
    done: AtomicUsize,
    panicked: AtomicBool,
    sleepers: AtomicUsize,
    shutdown: AtomicBool,
    lock: Mutex<()>,
    wake: Condvar,
}

// SAFETY: `job` is only written by the thread that owns the pool while no worker reads it (between jobs, after
// every worker reported done), and only read by workers between an epoch bump and their `done` report.
unsafe impl Sync for Shared {}
unsafe impl Send for Shared {}

pub struct Pool {
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
}

impl Pool {
    /// A pool where jobs run on `threads` threads in all: the caller and `threads - 1` workers.
    pub fn new(threads: usize) -> std::io::Result<Self> {
        let shared = Arc::new(Shared {
            epoch: AtomicU64::new(0),
            job: UnsafeCell::new(None),
            n: AtomicUsize::new(0),
            next: (0..threads.max(1)).map(|_| AtomicUsize::new(0)).collect(),
            done: AtomicUsize::new(0),
            panicked: AtomicBool::new(false),
            sleepers: AtomicUsize::new(0),
            shutdown: AtomicBool::new(false),
            lock: Mutex::new(()),
            wake: Condvar::new(),
        });
        let workers = (1..threads.max(1))
            .map(|i| {
                let s = shared.clone();
                std::thread::Builder::new()
                    .name(format!("bsp-env-{i}"))
                    .spawn(move || worker(&s, i))
            })
            .collect::<std::io::Result<Vec<_>>>()?;
        Ok(Self { shared, workers })
    }

    /// Calls `f(i, &mut items[i])` once for every index, spread over the pool, and returns the results in index
    /// order.
    pub fn map_mut<E: Send, T: Send>(
        &self,
        items: &mut [E],
        f: impl Fn(usize, &mut E) -> T + Sync,
    ) -> Vec<T> {
        let n = items.len();
        let mut out: Vec<MaybeUninit<T>> = (0..n).map(|_| MaybeUninit::uninit()).collect();
        let (items_ptr, out_ptr) = (SendPtr(items.as_mut_ptr()), SendPtr(out.as_mut_ptr()));
        let job = |i: usize| {
            // SAFETY: `run` calls this once per index in 0..n, so no two calls alias one element, and returns only
            // after every call has finished, while `items` and `out` are still borrowed here.
            unsafe {
                let r = f(i, &mut *items_ptr.get().add(i));
                (*out_ptr.get().add(i)).write(r);
            }
        };
        self.run(n, &job);
        // SAFETY: `run` returned normally, so every slot was written.
        out.into_iter()
            .map(|v| unsafe { v.assume_init() })
            .collect()
    }

    fn run(&self, n: usize, job: &(dyn Fn(usize) + Sync)) {
        let s = &*self.shared;
        if self.workers.is_empty() {
            (0..n).for_each(job);
            return;
        }
        // SAFETY: the 'static lifetime is a lie told only for the duration of this call: every worker reports done
        // (and stops touching the job) before it returns, and the slot is cleared again below.
        unsafe {
            let job: Job = std::mem::transmute::<&(dyn Fn(usize) + Sync), Job>(job);
            *s.job.get() = Some(job);
        }
        s.n.store(n, Relaxed);
        for (t, next) in s.next.iter().enumerate() {
            next.store(share(n, s.next.len(), t).start, Relaxed);
        }
        s.done.store(0, Relaxed);
        s.epoch.fetch_add(1, SeqCst);
        if s.sleepers.load(SeqCst) > 0 {
            let _g = s.lock.lock().unwrap_or_else(|e| e.into_inner());
            s.wake.notify_all();
        }
        claim_and_run(s, 0, job);
        let mut spins = 0u32;
        while s.done.load(Acquire) < self.workers.len() {
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(1024) {
                std::thread::yield_now();
            } else {
                std::hint::spin_loop();
            }
        }
        // SAFETY: no worker reads the job now.
        unsafe { *s.job.get() = None };
        if s.panicked.swap(false, SeqCst) {
            panic!("a vector-env job panicked on a worker thread");
        }
    }
}

/// The indices of `n` that thread `t` of `threads` owns.
fn share(n: usize, threads: usize, t: usize) -> std::ops::Range<usize> {
    t * n / threads..(t + 1) * n / threads
}

/// Runs thread `me`'s share, then whatever is left of the other shares.
fn claim_and_run(s: &Shared, me: usize, job: &(dyn Fn(usize) + Sync)) {
    let (n, threads) = (s.n.load(Relaxed), s.next.len());
    for t in (0..threads).map(|k| (me + k) % threads) {
        let end = share(n, threads, t).end;
        loop {
            let i = s.next[t].fetch_add(1, Relaxed);
            if i >= end {
                break;
            }
            if catch_unwind(AssertUnwindSafe(|| job(i))).is_err() {
                s.panicked.store(true, SeqCst);
            }
        }
    }
}

fn worker(s: &Shared, me: usize) {
    let mut seen = 0;
    loop {
        seen = wait_for_job(s, seen);
        if s.shutdown.load(SeqCst) {
            return;
        }
        // SAFETY: the job was published before the epoch bump this thread has just seen (SeqCst/Acquire).
        let job = unsafe { (*s.job.get()).map(|j| &*j) };
        if let Some(job) = job {
            claim_and_run(s, me, job);
        }
        s.done.fetch_add(1, Release);
    }
}

/// Waits until the epoch moves past `seen` (or shutdown), spinning first, then parking.
fn wait_for_job(s: &Shared, seen: u64) -> u64 {
    let start = Instant::now();
    let mut spins = 0u32;
    loop {
        let e = s.epoch.load(Acquire);
        if e != seen || s.shutdown.load(Relaxed) {
            return e;
        }
        spins = spins.wrapping_add(1);
        if spins.is_multiple_of(256) && start.elapsed() > SPIN_FOR {
            break;
        }
        std::hint::spin_loop();
    }
    let mut g = s.lock.lock().unwrap_or_else(|e| e.into_inner());
    s.sleepers.fetch_add(1, SeqCst);
    loop {
        let e = s.epoch.load(SeqCst);
        if e != seen || s.shutdown.load(SeqCst) {
            s.sleepers.fetch_sub(1, SeqCst);
            return e;
        }
        g = s.wake.wait(g).unwrap_or_else(|e| e.into_inner());
    }
}

impl Drop for Pool {
    fn drop(&mut self) {
        let s = &*self.shared;
        s.shutdown.store(true, SeqCst);
        s.epoch.fetch_add(1, SeqCst);
        {
            let _g = s.lock.lock().unwrap_or_else(|e| e.into_inner());
            s.wake.notify_all();
        }
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

struct SendPtr<T>(*mut T);
// SAFETY: used only inside `map_mut`, where every index is touched by exactly one thread.
unsafe impl<T: Send> Send for SendPtr<T> {}
unsafe impl<T: Send> Sync for SendPtr<T> {}
impl<T> SendPtr<T> {
    /// A method, so closures capture the whole (Sync) wrapper rather than the raw pointer field.
    fn get(&self) -> *mut T {
        self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_index_runs_once_in_order_on_any_thread_count() {
        for threads in [1, 2, 3] {
            let pool = Pool::new(threads).unwrap();
            for round in 0..200 {
                let mut items: Vec<u64> = (0..17).collect();
                let out = pool.map_mut(&mut items, |i, x| {
                    *x += 1;
                    (i as u64) * 1000 + round
                });
                assert_eq!(items, (1..18).collect::<Vec<u64>>());
                assert_eq!(out, (0..17).map(|i| i * 1000 + round).collect::<Vec<u64>>());
            }
            // Parked workers wake up for later jobs.
            std::thread::sleep(SPIN_FOR * 3);
            let mut items = vec![0u8; 5];
            assert_eq!(pool.map_mut(&mut items, |i, _| i), vec![0, 1, 2, 3, 4]);
        }
    }

    #[test]
    fn a_panicking_job_panics_the_caller_and_the_pool_survives() {
        let pool = Pool::new(2).unwrap();
        let mut items = vec![0; 8];
        let r = catch_unwind(AssertUnwindSafe(|| {
            pool.map_mut(&mut items, |i, _| {
                if i == 5 {
                    panic!("boom")
                }
            })
        }));
        assert!(r.is_err());
        assert_eq!(pool.map_mut(&mut items, |i, _| i).len(), 8);
    }
}
