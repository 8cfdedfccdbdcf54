//! How the core runs independent pieces of work: through an [`Executor`]
//! its caller passes in. The core itself starts no threads; an estimator
//! splits its work into tasks that each write only their own output, in a
//! split fixed by the problem (components, queries), never by the number
//! of threads, and reduces the outputs in task order afterwards. So the
//! result is the same bits whatever executor runs the tasks.

/// Runs a batch of independent tasks, in any order and on any threads, and
/// returns once every task has run.
pub trait Executor {
    /// Runs every task of `tasks` once.
    fn run<'a>(&self, tasks: Vec<Box<dyn FnOnce() + Send + 'a>>);

    /// How many tasks it runs at once (1 for [`Sequential`]); estimators
    /// may use it to decide whether splitting pays, never to split
    /// differently.
    fn width(&self) -> usize {
        1
    }
}

/// Runs the tasks one after the other on the caller's thread.
#[derive(Clone, Copy, Debug, Default)]
pub struct Sequential;

impl Executor for Sequential {
    fn run<'a>(&self, tasks: Vec<Box<dyn FnOnce() + Send + 'a>>) {
        for task in tasks {
            task();
        }
    }
}

/// `f(i)` for `i` in `0..n` through `exec`, the results in index order.
pub fn map<T: Send>(exec: &dyn Executor, n: usize, f: &(dyn Fn(usize) -> T + Sync)) -> Vec<T> {
    let mut slots: Vec<Option<T>> = (0..n).map(|_| None).collect();
    let tasks: Vec<Box<dyn FnOnce() + Send + '_>> = slots
        .iter_mut()
        .enumerate()
        .map(|(i, slot)| Box::new(move || *slot = Some(f(i))) as Box<dyn FnOnce() + Send + '_>)
        .collect();
    exec.run(tasks);
    slots.into_iter().map(|s| s.expect("an executor runs every task")).collect()
}

/// `f(i, &mut items[i])` for every item through `exec`, the results in
/// index order: each task owns its item (a buffer it reuses, say) for the
/// time it runs. The tasks are handed out in decreasing order of
/// `cost(&items[i])` (ties in index order), so that on several threads the
/// largest do not come last; the order changes no result.
pub fn map_mut<S: Send, T: Send>(
    exec: &dyn Executor,
    items: &mut [S],
    cost: &dyn Fn(&S) -> usize,
    f: &(dyn Fn(usize, &mut S) -> T + Sync),
) -> Vec<T> {
    map_mut_after(exec, None, items, cost, f)
}

/// [`map_mut`] with `first`, if any, handed out ahead of the items in the
/// same batch: work that does not depend on them runs beside them instead
/// of before or after.
pub fn map_mut_after<'a, S: Send, T: Send>(
    exec: &dyn Executor,
    first: Option<Box<dyn FnOnce() + Send + 'a>>,
    items: &'a mut [S],
    cost: &dyn Fn(&S) -> usize,
    f: &'a (dyn Fn(usize, &mut S) -> T + Sync),
) -> Vec<T> {
    let mut slots: Vec<Option<T>> = (0..items.len()).map(|_| None).collect();
    let mut order: Vec<(usize, (&mut Option<T>, &mut S))> =
        slots.iter_mut().zip(items.iter_mut()).enumerate().collect();
    order.sort_by_key(|(i, (_, item))| (std::cmp::Reverse(cost(item)), *i));
    let tasks: Vec<Box<dyn FnOnce() + Send + '_>> = first
        .into_iter()
        .chain(order.into_iter().map(|(i, (slot, item))| {
            Box::new(move || *slot = Some(f(i, item))) as Box<dyn FnOnce() + Send + '_>
        }))
        .collect();
    exec.run(tasks);
    slots.into_iter().map(|s| s.expect("an executor runs every task")).collect()
}
