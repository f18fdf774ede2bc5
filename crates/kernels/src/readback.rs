//! Device → host reads of the model and training path, counted.
//!
//! On a GPU every read is a transfer and a synchronisation point, so the model's and the
//! training loop's reads all go through these functions and are counted per thread (a
//! training step runs on one thread; counting per thread keeps tests that run side by side
//! apart). The benchmark reports the count of a step on each backend. On flex and ndarray the
//! same reads are copies within RAM; the host kernels, which run only there, read their inputs
//! directly and are not counted.

use std::cell::Cell;

use burn::prelude::*;

thread_local! {
    static READS: Cell<Readbacks> = const { Cell::new(Readbacks { reads: 0, bytes: 0 }) };
}

/// Reads counted on one thread.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Readbacks {
    /// Device → host reads.
    pub reads: u64,
    /// Bytes they carried (as stored on the host: 4 per f32, 8 per i64).
    pub bytes: u64,
}

impl std::ops::Sub for Readbacks {
    type Output = Readbacks;

    fn sub(self, earlier: Readbacks) -> Readbacks {
        Readbacks { reads: self.reads - earlier.reads, bytes: self.bytes - earlier.bytes }
    }
}

/// The reads counted on this thread so far.
pub fn on_this_thread() -> Readbacks {
    READS.with(Cell::get)
}

/// Runs `f` and returns its result with the reads it made on this thread.
pub fn counted<T>(f: impl FnOnce() -> T) -> (T, Readbacks) {
    let before = on_this_thread();
    let out = f();
    (out, on_this_thread() - before)
}

fn count(bytes: usize) {
    READS.with(|r| {
        let now = r.get();
        r.set(Readbacks { reads: now.reads + 1, bytes: now.bytes + bytes as u64 });
    });
}

/// A float tensor's values, row-major.
pub fn floats<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    let values = t.into_data().convert::<f32>().try_into_vec::<f32>().expect("a float tensor");
    count(values.len() * size_of::<f32>());
    values
}

/// An int tensor's values, row-major.
pub fn ints<const D: usize>(t: Tensor<D, Int>) -> Vec<i64> {
    let values = t.into_data().convert::<i64>().try_into_vec::<i64>().expect("an int tensor");
    count(values.len() * size_of::<i64>());
    values
}

/// A bool tensor's values, row-major (read as ints: backends store bools differently).
pub fn bools<const D: usize>(t: Tensor<D, Bool>) -> Vec<bool> {
    ints(t.int()).into_iter().map(|v| v != 0).collect()
}

/// The value of a one-element float tensor.
///
/// # Panics
/// If the tensor does not hold exactly one value.
pub fn scalar(t: Tensor<1>) -> f32 {
    let values = floats(t);
    assert_eq!(values.len(), 1, "a scalar read of {} values", values.len());
    values[0]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_are_counted_with_their_bytes_on_the_calling_thread() {
        let device = Device::flex();
        let f = Tensor::<2>::from_floats([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], &device);
        let i = Tensor::<1, Int>::from_ints([7, 8], &device);
        let (values, n) = counted(|| {
            let a = floats(f.clone());
            let b = ints(i.clone());
            let c = bools(i.clone().equal_elem(8));
            let d = scalar(f.clone().sum());
            (a, b, c, d)
        });
        assert_eq!(values.0, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert_eq!(values.1, [7, 8]);
        assert_eq!(values.2, [false, true]);
        assert_eq!(values.3, 21.0);
        assert_eq!(n, Readbacks { reads: 4, bytes: 6 * 4 + 2 * 8 + 2 * 8 + 4 });
        // another thread's reads are its own
        let other = std::thread::spawn(move || counted(|| floats(f)).1).join().unwrap();
        assert_eq!(other, Readbacks { reads: 1, bytes: 24 });
        assert_eq!(counted(|| ()).1, Readbacks::default());
    }
}
