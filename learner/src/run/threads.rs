//! The executor that runs a trial's independent learner work (mixture
//! components, LocalREPS queries) on several threads.
//!
//! The math core splits its work into tasks by the problem (a component, a
//! query), never by the number of threads, and reduces their outputs in
//! task order (see `core::exec`), so what a trial computes is the same bits
//! whichever executor runs it; this one only decides which thread runs
//! which task.

use std::any::Any;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::core::exec::Executor;

type Task<'a> = Box<dyn FnOnce() + Send + 'a>;

/// How long a thread that waits (a helper for the next batch, the caller
/// for a batch's last task) spins before it sleeps. A fit hands out its
/// batches tens of microseconds apart, and waking a sleeping thread costs
/// about as much; between the learner steps the threads sleep.
const SPIN: Duration = Duration::from_micros(200);

/// Spins until `done()` or [`SPIN`] has passed; whether `done()` held.
/// It yields the core between short spins, so that on a machine with more
/// runnable threads than cores the thread it waits for (or any other) runs
/// instead.
fn spin_until(done: impl Fn() -> bool) -> bool {
    let start = Instant::now();
    loop {
        for _ in 0..16 {
            if done() {
                return true;
            }
            std::hint::spin_loop();
        }
        if start.elapsed() >= SPIN {
            return done();
        }
        std::thread::yield_now();
    }
}

/// One call of [`Executor::run`]: its tasks, the next one to start, how
/// many have not finished yet, and the first panic.
struct Batch {
    tasks: Vec<Mutex<Option<Task<'static>>>>,
    next: AtomicUsize,
    unfinished: AtomicUsize,
    /// Whether the caller sleeps on `finished` (or is about to): only then
    /// does the last task wake it, a system call a batch saved.
    sleeping: AtomicBool,
    lock: Mutex<()>,
    finished: Condvar,
    panic: Mutex<Option<Box<dyn Any + Send>>>,
}

impl Batch {
    /// Runs tasks not yet started until there are none left.
    fn work(&self) {
        loop {
            let i = self.next.fetch_add(1, Ordering::Relaxed);
            let Some(slot) = self.tasks.get(i) else { break };
            let task = slot.lock().unwrap_or_else(PoisonError::into_inner).take();
            if let Some(task) = task {
                if let Err(payload) = std::panic::catch_unwind(std::panic::AssertUnwindSafe(task)) {
                    self.panic.lock().unwrap_or_else(PoisonError::into_inner).get_or_insert(payload);
                }
                // The count and then the flag, the caller the flag and then
                // the count (both sequentially consistent): one of the two
                // sees the other's write, so either the caller finds the
                // count at zero or this finds the caller asleep. Under the
                // lock, which the caller holds until it waits, the
                // notification cannot come before the wait.
                if self.unfinished.fetch_sub(1, Ordering::SeqCst) == 1 && self.sleeping.load(Ordering::SeqCst)
                {
                    let _guard = self.lock.lock().unwrap_or_else(PoisonError::into_inner);
                    self.finished.notify_all();
                }
            }
        }
    }

    /// Returns once every task has finished.
    fn wait(&self) {
        let done = || self.unfinished.load(Ordering::Acquire) == 0;
        if spin_until(done) {
            return;
        }
        let mut guard = self.lock.lock().unwrap_or_else(PoisonError::into_inner);
        self.sleeping.store(true, Ordering::SeqCst);
        while self.unfinished.load(Ordering::SeqCst) != 0 {
            guard = self.finished.wait(guard).unwrap_or_else(PoisonError::into_inner);
        }
    }
}

impl std::fmt::Debug for Batch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Batch").field("tasks", &self.tasks.len()).finish()
    }
}

/// What the caller shares with its helpers: the latest batch, numbered.
#[derive(Debug, Default)]
struct Board {
    batch: Mutex<Option<Arc<Batch>>>,
    posted: AtomicU64,
    stop: AtomicBool,
    /// Helpers asleep on `wake` (or about to be): a batch wakes them only
    /// if there are any, saving a system call a batch while they spin.
    sleepers: AtomicUsize,
    wake: Condvar,
}

impl Board {
    /// A helper's life: wait for a batch newer than the last it saw (spin,
    /// then sleep), help with it, repeat until told to stop.
    fn serve(&self) {
        let mut seen = 0;
        loop {
            let fresh = || self.posted.load(Ordering::Acquire) != seen || self.stop.load(Ordering::Acquire);
            if !spin_until(fresh) {
                // Counted under the lock, under which a batch is posted: a
                // poster that takes the lock after this sees the count, one
                // that took it before left a batch that `fresh` sees.
                let mut guard = self.batch.lock().unwrap_or_else(PoisonError::into_inner);
                self.sleepers.fetch_add(1, Ordering::SeqCst);
                while !fresh() {
                    guard = self.wake.wait(guard).unwrap_or_else(PoisonError::into_inner);
                }
                self.sleepers.fetch_sub(1, Ordering::SeqCst);
            }
            if self.stop.load(Ordering::Acquire) {
                return;
            }
            let batch = {
                let guard = self.batch.lock().unwrap_or_else(PoisonError::into_inner);
                seen = self.posted.load(Ordering::Acquire);
                guard.clone()
            };
            if let Some(batch) = batch {
                batch.work();
            }
        }
    }
}

/// Runs tasks on up to `n` threads: the caller's and `n − 1` helper
/// threads started once and kept for the executor's life (starting a thread
/// costs about as much as a mixture component's update), each taking the
/// next task not yet started. A task's panic is raised again in the caller
/// once every task of its batch has finished.
#[derive(Debug)]
pub struct Threads {
    n: usize,
    board: Arc<Board>,
    helpers: Vec<JoinHandle<()>>,
}

impl Threads {
    /// At most `n` threads at once (`0` counts as 1).
    #[must_use]
    pub fn new(n: usize) -> Self {
        let n = n.max(1);
        let board = Arc::new(Board::default());
        let helpers = (1..n)
            .filter_map(|i| {
                let board = Arc::clone(&board);
                std::thread::Builder::new().name(format!("learner-{i}")).spawn(move || board.serve()).ok()
            })
            .collect::<Vec<_>>();
        // A helper that could not start leaves its tasks to the others.
        Self { n: helpers.len() + 1, board, helpers }
    }
}

impl Drop for Threads {
    fn drop(&mut self) {
        {
            let _guard = self.board.batch.lock().unwrap_or_else(PoisonError::into_inner);
            self.board.stop.store(true, Ordering::Release);
        }
        self.board.wake.notify_all();
        for handle in self.helpers.drain(..) {
            let _ = handle.join();
        }
    }
}

/// Erases the lifetime of a task so that a helper thread that outlives it
/// can hold it.
///
/// # Safety
/// The caller must not return before the task has run (or been dropped):
/// [`Threads::run`] waits until every task of its batch has finished, as
/// `std::thread::scope` waits for its threads.
#[allow(unsafe_code)]
unsafe fn erase<'a>(task: Task<'a>) -> Task<'static> {
    // SAFETY: only the lifetime changes (same layout); the caller keeps
    // everything the task borrows alive until it has run.
    unsafe { std::mem::transmute::<Task<'a>, Task<'static>>(task) }
}

impl Executor for Threads {
    fn run<'a>(&self, tasks: Vec<Task<'a>>) {
        if self.n == 1 || tasks.len() < 2 {
            tasks.into_iter().for_each(|task| task());
            return;
        }
        let count = tasks.len();
        let batch = Arc::new(Batch {
            #[allow(unsafe_code)]
            // SAFETY: this function returns only after `unfinished` has
            // dropped to 0, that is after every task has run; a helper that
            // still holds the batch afterwards finds no task in it.
            tasks: tasks.into_iter().map(|t| Mutex::new(Some(unsafe { erase(t) }))).collect(),
            next: AtomicUsize::new(0),
            unfinished: AtomicUsize::new(count),
            sleeping: AtomicBool::new(false),
            lock: Mutex::new(()),
            finished: Condvar::new(),
            panic: Mutex::new(None),
        });
        {
            let mut guard = self.board.batch.lock().unwrap_or_else(PoisonError::into_inner);
            *guard = Some(Arc::clone(&batch));
            self.board.posted.fetch_add(1, Ordering::Release);
        }
        if self.board.sleepers.load(Ordering::SeqCst) > 0 {
            self.board.wake.notify_all();
        }
        batch.work();
        batch.wait();
        // The board keeps no finished batch (its tasks are gone anyway).
        {
            let mut guard = self.board.batch.lock().unwrap_or_else(PoisonError::into_inner);
            if guard.as_ref().is_some_and(|b| Arc::ptr_eq(b, &batch)) {
                *guard = None;
            }
        }
        let panic = batch.panic.lock().unwrap_or_else(PoisonError::into_inner).take();
        if let Some(payload) = panic {
            std::panic::resume_unwind(payload);
        }
    }

    fn width(&self) -> usize {
        self.n
    }
}

#[cfg(test)]
mod tests {
    use curio_proto::{Purpose, StreamKey};
    use faer::Mat;

    use super::*;
    use crate::core::exec::{Sequential, map, map_mut};
    use crate::core::policy::GmmParams;

    #[test]
    fn every_task_runs_once_and_results_keep_their_order() {
        for n in [1, 2, 3, 8] {
            let threads = Threads::new(n);
            for round in 0..20 {
                let out = map(&threads, 50, &|i| i * i + round);
                assert_eq!(out, (0..50).map(|i| i * i + round).collect::<Vec<_>>(), "{n} threads");
            }
        }
    }

    /// A task's panic reaches the caller after the other tasks have run,
    /// and the executor keeps working.
    #[test]
    fn a_panicking_task_panics_the_caller_after_the_batch() {
        let threads = Threads::new(2);
        let ran = AtomicUsize::new(0);
        let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            map(&threads, 8, &|i| {
                ran.fetch_add(1, Ordering::SeqCst);
                assert!(i != 3, "task 3 fails");
            })
        }));
        assert!(caught.is_err());
        assert_eq!(ran.load(Ordering::SeqCst), 8);
        assert_eq!(map(&threads, 4, &|i| i), vec![0, 1, 2, 3]);
    }

    /// Two tasks of one batch run at the same time, on the caller's thread
    /// and the helper's, both while the helper is still spinning after the
    /// last batch and after it has gone to sleep.
    #[test]
    fn two_tasks_of_a_batch_run_at_once_whether_the_helper_spins_or_sleeps() {
        let threads = Threads::new(2);
        for round in 0..6 {
            if round % 2 == 1 {
                // Past the spin: the helper sleeps until the next batch.
                std::thread::sleep(SPIN * 5);
            }
            let started = AtomicUsize::new(0);
            let met = map(&threads, 2, &|_| {
                started.fetch_add(1, Ordering::SeqCst);
                let deadline = Instant::now() + Duration::from_secs(20);
                while started.load(Ordering::SeqCst) < 2 && Instant::now() < deadline {
                    std::thread::yield_now();
                }
                started.load(Ordering::SeqCst) == 2
            });
            assert_eq!(met, [true, true], "round {round}: the tasks did not overlap");
        }
    }

    /// A caller whose batch outlasts its spin sleeps until the last task
    /// wakes it, and one whose helper finishes within the spin does not
    /// need waking: both return with every task run, many times over, the
    /// task that starts second (most often the helper's) the longer one.
    #[test]
    fn the_caller_returns_whether_it_sleeps_or_spins_until_the_last_task() {
        let threads = Threads::new(2);
        for round in 0..40 {
            let long = if round % 2 == 0 { SPIN * 3 } else { Duration::from_micros(5) };
            let started = Instant::now();
            let order = AtomicUsize::new(0);
            let out = map(&threads, 2, &|i| {
                if order.fetch_add(1, Ordering::SeqCst) == 1 {
                    std::thread::sleep(long);
                }
                i
            });
            assert_eq!(out, [0, 1], "round {round}");
            assert!(started.elapsed() >= long, "round {round}: returned before its tasks ended");
            assert!(started.elapsed() < Duration::from_secs(20), "round {round}: woken late");
        }
    }

    /// `map_mut` hands out the costliest items first and returns the
    /// results in index order, each item visited once.
    #[test]
    fn map_mut_keeps_index_order_whatever_the_costs() {
        let threads = Threads::new(2);
        for exec in [&threads as &dyn Executor, &Sequential] {
            let mut items: Vec<(usize, usize)> = (0..9).map(|i| ((i * 7) % 5, 0)).collect();
            let order = Mutex::new(Vec::new());
            let out = map_mut(exec, &mut items, &|item| item.0, &|i, item| {
                order.lock().unwrap().push(item.0);
                item.1 += 1;
                i * 10
            });
            assert_eq!(out, (0..9).map(|i| i * 10).collect::<Vec<_>>());
            assert!(items.iter().all(|item| item.1 == 1), "{items:?}");
            if exec.width() == 1 {
                let order = order.into_inner().unwrap();
                assert!(order.windows(2).all(|w| w[0] >= w[1]), "{order:?}");
            }
        }
    }

    /// The mixture fit gives the same bits on 1, 2 and 3 threads as on the
    /// caller's thread alone.
    #[test]
    fn the_mixture_fit_is_the_same_bits_on_any_number_of_threads() {
        let mut s = StreamKey::new(5, 0, 0, Purpose::TEST, 0).stream();
        let (n, d) = (240, 9);
        let data = Mat::from_fn(n, d, |i, j| (i % 5) as f64 * (j as f64).cos() + s.standard_normal());
        let weights: Vec<f64> = (0..n).map(|_| s.uniform()).collect();
        let params = GmmParams::new(6).unwrap();
        let fit = |exec: &dyn Executor| {
            let mut stream = StreamKey::new(6, 0, 0, Purpose::GMM_INIT, 0).stream();
            params.fit_with(data.as_ref(), &weights, &mut stream, exec).unwrap()
        };
        let reference = fit(&Sequential);
        for threads in [1, 2, 3] {
            let other = fit(&Threads::new(threads));
            assert_eq!(other.model, reference.model, "{threads} threads");
            assert_eq!(other.objective, reference.objective, "{threads} threads");
        }
    }
}
