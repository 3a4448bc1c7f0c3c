//! Preallocated ring storage of step payloads (frame, proprio, state, action as on the
//! wire), one fixed-size record per slot. Allocated zeroed (calloc: pages become resident
//! only when a step is written), written under the table lock, read without it by batch
//! workers, the checkpointer and the journal through a pin on the slots they read (the
//! table's `Pin`, `table/state.rs`, holds every record access): the pin protocol
//! guarantees a slot is never written while a reader holds it.

use std::alloc::{Layout, alloc_zeroed, dealloc};

/// Why the ring could not be allocated.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("cannot allocate {bytes} bytes of replay storage ({slots} slots of {record} bytes)")]
pub struct RingAllocError {
    /// Bytes asked for.
    pub bytes: usize,
    /// Slots.
    pub slots: usize,
    /// Bytes per slot.
    pub record: usize,
}

/// Fixed-size records in one zeroed allocation.
pub struct Ring {
    ptr: *mut u8,
    layout: Layout,
    record: usize,
    slots: usize,
    /// A zeroed record, read in place of one a reader may not read.
    blank: Vec<u8>,
}

// SAFETY: the ring is plain bytes; concurrent access is coordinated by the table's pins
// (writers never touch a slot a reader pinned, readers never read an unpinned slot
// without the table lock).
unsafe impl Send for Ring {}
// SAFETY: as above.
unsafe impl Sync for Ring {}

impl Ring {
    /// Allocates `slots` records of `record` bytes (rounded up to 64).
    pub fn new(slots: usize, record: usize) -> Result<Self, RingAllocError> {
        let record = record.max(1).next_multiple_of(64);
        let err = RingAllocError {
            bytes: slots.saturating_mul(record),
            slots,
            record,
        };
        let bytes = slots.checked_mul(record).ok_or(err.clone())?;
        let layout = Layout::from_size_align(bytes.max(64), 64).map_err(|_| err.clone())?;
        // SAFETY: the layout has a non-zero size.
        let ptr = unsafe { alloc_zeroed(layout) };
        if ptr.is_null() {
            return Err(err);
        }
        Ok(Ring {
            ptr,
            layout,
            record,
            slots,
            blank: vec![0; record],
        })
    }

    /// Bytes per record (a multiple of 64).
    pub fn record_bytes(&self) -> usize {
        self.record
    }

    /// A zeroed record of the ring's size.
    pub fn blank(&self) -> &[u8] {
        &self.blank
    }

    /// Number of slots.
    pub fn slots(&self) -> usize {
        self.slots
    }

    /// The record of a slot, for reading.
    ///
    /// # Safety
    /// No thread may write this slot while the returned slice lives (hold the table lock,
    /// or a pin covering the slot's step).
    pub unsafe fn record(&self, slot: usize) -> &[u8] {
        assert!(slot < self.slots, "ring slot {slot} out of {}", self.slots);
        // SAFETY: in bounds; the caller excludes concurrent writers.
        unsafe { std::slice::from_raw_parts(self.ptr.add(slot * self.record), self.record) }
    }

    /// The record of a slot, for writing.
    ///
    /// # Safety
    /// The caller holds the table lock and no pin covers the slot's current step, so no
    /// other reference to this record exists.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn record_mut(&self, slot: usize) -> &mut [u8] {
        assert!(slot < self.slots, "ring slot {slot} out of {}", self.slots);
        // SAFETY: in bounds; exclusive by the caller's contract.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(slot * self.record), self.record) }
    }
}

impl Drop for Ring {
    fn drop(&mut self) {
        // SAFETY: allocated in `new` with this layout.
        unsafe { dealloc(self.ptr, self.layout) }
    }
}

impl std::fmt::Debug for Ring {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Ring {{ slots: {}, record: {} }}",
            self.slots, self.record
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_are_aligned_zeroed_and_separate() {
        let ring = Ring::new(4, 100).unwrap();
        assert_eq!(ring.record_bytes(), 128);
        // SAFETY: single-threaded test.
        unsafe {
            assert!(ring.record(3).iter().all(|&b| b == 0));
            ring.record_mut(1).fill(7);
            assert!(ring.record(0).iter().all(|&b| b == 0));
            assert!(ring.record(1).iter().all(|&b| b == 7));
            assert!(ring.record(2).iter().all(|&b| b == 0));
            assert_eq!(ring.record(2).as_ptr() as usize % 64, 0);
        }
    }

    #[test]
    fn absurd_sizes_fail_cleanly() {
        assert!(Ring::new(usize::MAX / 2, 1000).is_err());
    }
}
