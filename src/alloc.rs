//! The binary's global allocator: the system allocator, with transparent huge pages asked for
//! (`madvise(MADV_HUGEPAGE)`) on every block of at least [`HUGE_BLOCK_MIN`].
//!
//! Why: a large map's solvers allocate, fill and free grid-sized vectors (hundreds of MB each)
//! many times per run — the multigrid hierarchy and Newton systems of every step, the layers, the
//! EXR rows. glibc serves each from a fresh `mmap`, so every 4 KiB page is faulted in and zeroed
//! again; with the kernel's THP mode `madvise` (Debian's default) nothing asks for 2 MiB pages.
//! Measured on an empty 512 × 65 536 tile of the campus mrf-filter job (one thread, this 2-core
//! VM): 62 % of the time in the kernel's fault path, 55–62 s; with huge pages on the large blocks
//! (the same as `GLIBC_TUNABLES=glibc.malloc.hugetlb=1`) 27.5 s. Where THP is `never` the advice is
//! ignored and nothing changes; the bits computed never depend on it.

use std::alloc::{GlobalAlloc, Layout, System};

/// Blocks from this size up are advised (glibc `mmap`s them: above its mmap threshold, which
/// grows to at most 32 MiB).
pub const HUGE_BLOCK_MIN: usize = 4 << 20;

const HUGE_PAGE: usize = 2 << 20;

/// [`System`], with huge pages advised on large blocks (module docs).
pub struct HugePages;

/// Advise the 2 MiB-aligned pages inside `[p, p + len)`; a failed advice is ignored.
fn advise(p: *mut u8, len: usize) {
    if p.is_null() || len < HUGE_BLOCK_MIN {
        return;
    }
    let start = (p as usize).next_multiple_of(HUGE_PAGE);
    let end = (p as usize + len) & !(HUGE_PAGE - 1);
    if end > start {
        // SAFETY: the range lies inside the block just returned by the system allocator; advice
        // changes how its pages are backed, never their contents.
        unsafe {
            libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE);
        }
    }
}

// SAFETY: every call is forwarded to `System` with the same arguments; `advise` only hints.
unsafe impl GlobalAlloc for HugePages {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: the caller's contract is System's.
        let p = unsafe { System.alloc(layout) };
        advise(p, layout.size());
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        // SAFETY: as `alloc`.
        let p = unsafe { System.alloc_zeroed(layout) };
        advise(p, layout.size());
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as `alloc`.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: as `alloc`.
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        advise(p, new_size);
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Large and small blocks come back usable, zeroed where asked, and keep their contents
    /// through a growing realloc.
    #[test]
    fn huge_pages_allocator_round_trips() {
        let a = HugePages;
        for size in [
            64,
            HUGE_BLOCK_MIN - 1,
            HUGE_BLOCK_MIN,
            3 * HUGE_BLOCK_MIN + 12345,
        ] {
            let layout = Layout::from_size_align(size, 64).unwrap();
            // SAFETY: non-zero size; freed with the same layout.
            unsafe {
                let p = a.alloc_zeroed(layout);
                assert!(!p.is_null());
                assert!((0..size).step_by(4093).all(|i| *p.add(i) == 0));
                *p.add(size - 1) = 7;
                let q = a.realloc(p, layout, 2 * size);
                assert!(!q.is_null());
                assert_eq!(*q.add(size - 1), 7);
                a.dealloc(q, Layout::from_size_align(2 * size, 64).unwrap());
            }
        }
    }
}
