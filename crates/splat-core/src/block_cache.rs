//! A global allocator that keeps freed large blocks for the next call instead of handing
//! them back to the operating system.
//!
//! Each rasterizer call allocates its work lists, records and outputs afresh (a few MB at
//! 20k Gaussians / 128²) and frees them when the backward pass is done. The system allocator
//! serves blocks that large with `mmap` and returns them with `munmap`, so every call pays a
//! page fault, and the kernel's zeroing, for each 4 KiB it touches: a fifth of the CPU time
//! of a forward+backward call at 20k / 128² (benches/RESULTS.md). This allocator keeps up to
//! [`SLOTS`] freed blocks of at least [`LARGE`] bytes, [`KEPT_BYTES`] in all, and serves a
//! later request from the smallest kept block that fits it without wasting more than half;
//! everything else goes to the system allocator unchanged.
//!
//! A crate that links splat-core chooses it as its allocator (the Python extension does):
//!
//! ```ignore
//! #[global_allocator]
//! static ALLOCATOR: splat_core::BlockCache = splat_core::BlockCache::new();
//! ```
//!
//! `QSGF_BLOCK_CACHE=0` in the environment makes it the system allocator and nothing else
//! (read at the first large allocation), for comparison or to give memory back at once.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Mutex;

/// Blocks of at least this many bytes are kept (smaller ones the system allocator keeps in
/// its own heap already).
pub const LARGE: usize = 128 << 10;
/// The most blocks kept at once.
pub const SLOTS: usize = 64;
/// The most bytes kept at once.
pub const KEPT_BYTES: usize = 512 << 20;
/// Bytes in front of every large block: its capacity, and the alignment of what follows.
const HEADER: usize = 64;

const UNKNOWN: u8 = 0;
const ON: u8 = 1;
const OFF: u8 = 2;

struct Kept {
    /// (start of the block, its capacity including the header), `len` of them valid.
    blocks: [(usize, usize); SLOTS],
    len: usize,
    bytes: usize,
}

/// See the module documentation.
pub struct BlockCache {
    kept: Mutex<Kept>,
    state: AtomicU8,
}

impl Default for BlockCache {
    fn default() -> Self {
        Self::new()
    }
}

impl BlockCache {
    pub const fn new() -> Self {
        BlockCache { kept: Mutex::new(Kept { blocks: [(0, 0); SLOTS], len: 0, bytes: 0 }), state: AtomicU8::new(UNKNOWN) }
    }

    /// A cache that keeps blocks whatever the environment says (for tests).
    pub const fn always_on() -> Self {
        BlockCache { kept: Mutex::new(Kept { blocks: [(0, 0); SLOTS], len: 0, bytes: 0 }), state: AtomicU8::new(ON) }
    }

    /// Number of blocks and bytes kept now.
    pub fn kept(&self) -> (usize, usize) {
        let k = self.kept.lock().unwrap_or_else(|e| e.into_inner());
        (k.len, k.bytes)
    }

    fn enabled(&self) -> bool {
        match self.state.load(Ordering::Relaxed) {
            ON => true,
            OFF => false,
            _ => {
                // Reading the variable allocates only small blocks, which never come here.
                let on = std::env::var_os("QSGF_BLOCK_CACHE").is_none_or(|v| v != "0");
                self.state.store(if on { ON } else { OFF }, Ordering::Relaxed);
                on
            }
        }
    }

    /// Whether a block of `layout` is ours (large, and the cache on): fixed for the process
    /// from its first large allocation on, so a block is freed by whoever allocated it.
    fn ours(&self, layout: &Layout) -> bool {
        layout.size() >= LARGE && layout.align() <= HEADER && self.enabled()
    }

    /// The smallest kept block of `need..=2 need` bytes, taken out of the cache.
    fn take(&self, need: usize) -> Option<(usize, usize)> {
        let mut k = self.kept.lock().unwrap_or_else(|e| e.into_inner());
        let len = k.len;
        let best = (0..len).filter(|&i| k.blocks[i].1 >= need && k.blocks[i].1 / 2 <= need).min_by_key(|&i| k.blocks[i].1)?;
        let block = k.blocks[best];
        k.blocks[best] = k.blocks[len - 1];
        k.len -= 1;
        k.bytes -= block.1;
        Some(block)
    }

    /// Keeps the block if there is room; false when the caller must free it.
    fn keep(&self, start: usize, capacity: usize) -> bool {
        let mut k = self.kept.lock().unwrap_or_else(|e| e.into_inner());
        if k.len == SLOTS || k.bytes + capacity > KEPT_BYTES {
            return false;
        }
        let len = k.len;
        k.blocks[len] = (start, capacity);
        k.len += 1;
        k.bytes += capacity;
        true
    }

    /// # Safety
    /// `layout` is ours (see `ours`).
    unsafe fn alloc_large(&self, layout: Layout, zeroed: bool) -> *mut u8 {
        let need = layout.size() + HEADER;
        if let Some((start, capacity)) = self.take(need) {
            let start = start as *mut u8;
            // SAFETY: the block holds `capacity >= need` bytes from `start`, 64-aligned.
            unsafe {
                (start as *mut usize).write(capacity);
                let user = start.add(HEADER);
                if zeroed {
                    std::ptr::write_bytes(user, 0, layout.size());
                }
                return user;
            }
        }
        // SAFETY: `need` is non-zero and HEADER a power of two.
        unsafe {
            let block = Layout::from_size_align_unchecked(need, HEADER);
            let start = if zeroed { System.alloc_zeroed(block) } else { System.alloc(block) };
            if start.is_null() {
                return start;
            }
            (start as *mut usize).write(need);
            start.add(HEADER)
        }
    }
}

impl Drop for BlockCache {
    /// Frees the kept blocks (a cache that is not the global allocator, e.g. in tests).
    fn drop(&mut self) {
        let k = self.kept.get_mut().unwrap_or_else(|e| e.into_inner());
        for &(start, capacity) in &k.blocks[..k.len] {
            // SAFETY: a kept block is a system block of `capacity` bytes, 64-aligned.
            unsafe { System.dealloc(start as *mut u8, Layout::from_size_align_unchecked(capacity, HEADER)) };
        }
        k.len = 0;
        k.bytes = 0;
    }
}

// SAFETY: our blocks are system blocks of `capacity` bytes (64-aligned) whose first HEADER
// bytes hold the capacity; the caller's pointer is HEADER bytes in, so it is 64-aligned and
// has at least `layout.size()` bytes behind it. A block is in the cache or handed out, never
// both (the cache's mutex orders taking and keeping). Everything else is the system's.
unsafe impl GlobalAlloc for BlockCache {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if self.ours(&layout) {
            unsafe { self.alloc_large(layout, false) }
        } else {
            unsafe { System.alloc(layout) }
        }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if self.ours(&layout) {
            unsafe { self.alloc_large(layout, true) }
        } else {
            unsafe { System.alloc_zeroed(layout) }
        }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if !self.ours(&layout) {
            return unsafe { System.dealloc(ptr, layout) };
        }
        unsafe {
            let start = ptr.sub(HEADER);
            let capacity = (start as *const usize).read();
            if !self.keep(start as usize, capacity) {
                System.dealloc(start, Layout::from_size_align_unchecked(capacity, HEADER));
            }
        }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: the caller guarantees `new_size`, rounded up to the alignment, fits isize.
        let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        match (self.ours(&layout), self.ours(&new_layout)) {
            (false, false) => unsafe { System.realloc(ptr, layout, new_size) },
            (true, true) if new_size + HEADER <= unsafe { (ptr.sub(HEADER) as *const usize).read() } => ptr,
            _ => unsafe {
                let new = self.alloc(new_layout);
                if !new.is_null() {
                    std::ptr::copy_nonoverlapping(ptr, new, layout.size().min(new_size));
                    self.dealloc(ptr, layout);
                }
                new
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout(size: usize, align: usize) -> Layout {
        Layout::from_size_align(size, align).unwrap()
    }

    #[test]
    fn a_freed_large_block_serves_the_next_request_that_fits() {
        let cache = BlockCache::always_on();
        unsafe {
            let a = cache.alloc(layout(1 << 20, 8));
            a.write_bytes(7, 1 << 20);
            cache.dealloc(a, layout(1 << 20, 8));
            assert_eq!(cache.kept(), (1, (1 << 20) + HEADER));
            // Smaller by up to half: the same block, zeroed when asked.
            let b = cache.alloc_zeroed(layout(600 << 10, 32));
            assert_eq!(b, a);
            assert_eq!(b as usize % 64, 0);
            assert!(std::slice::from_raw_parts(b, 600 << 10).iter().all(|&x| x == 0));
            assert_eq!(cache.kept(), (0, 0));
            cache.dealloc(b, layout(600 << 10, 32));
            // Less than half of the kept block: a new block, the kept one stays.
            let c = cache.alloc(layout(200 << 10, 8));
            assert_ne!(c, a);
            assert_eq!(cache.kept().0, 1);
            cache.dealloc(c, layout(200 << 10, 8));
            assert_eq!(cache.kept().0, 2);
        }
    }

    #[test]
    fn small_and_overaligned_blocks_are_the_systems() {
        let cache = BlockCache::always_on();
        unsafe {
            for l in [layout(1000, 8), layout(LARGE - 1, 8), layout(1 << 20, 128)] {
                let p = cache.alloc(l);
                assert_eq!(p as usize % l.align(), 0);
                cache.dealloc(p, l);
            }
        }
        assert_eq!(cache.kept(), (0, 0));
    }

    #[test]
    fn realloc_keeps_the_contents_across_the_size_threshold() {
        let cache = BlockCache::always_on();
        unsafe {
            let mut size = 1000;
            let mut p = cache.alloc(layout(size, 8));
            for i in 0..size {
                *p.add(i) = (i % 251) as u8;
            }
            for new_size in [300 << 10, 2 << 20, 400 << 10, 50_000, 10] {
                p = cache.realloc(p, layout(size, 8), new_size);
                let kept = size.min(new_size);
                assert!((0..kept).all(|i| *p.add(i) == (i % 251) as u8), "lost contents at {new_size}");
                for i in kept..new_size {
                    *p.add(i) = (i % 251) as u8;
                }
                size = new_size;
            }
            cache.dealloc(p, layout(size, 8));
        }
    }

    #[test]
    fn threads_taking_and_keeping_blocks_never_share_one() {
        use rayon::prelude::*;
        let cache = BlockCache::always_on();
        (0..1500usize).into_par_iter().for_each(|i| {
            let size = LARGE + (i % 7) * 40_000;
            let l = layout(size, 16);
            unsafe {
                let p = cache.alloc(l);
                let tag = (i % 251) as u8;
                p.write_bytes(tag, size);
                std::thread::yield_now();
                assert!(std::slice::from_raw_parts(p, size).iter().all(|&x| x == tag), "block {i} written by another");
                cache.dealloc(p, l);
            }
        });
        assert!(cache.kept().0 <= SLOTS);
    }

    #[test]
    fn the_cache_holds_at_most_its_slots_and_bytes() {
        let cache = BlockCache::always_on();
        unsafe {
            let l = layout(LARGE, 8);
            let blocks: Vec<_> = (0..SLOTS + 3).map(|_| cache.alloc(l)).collect();
            for &b in &blocks {
                cache.dealloc(b, l);
            }
            assert_eq!(cache.kept(), (SLOTS, SLOTS * (LARGE + HEADER)));
            let big = layout(KEPT_BYTES, 8);
            let b = cache.alloc(big);
            cache.dealloc(b, big); // no room: freed
            assert_eq!(cache.kept().0, SLOTS);
            let again: Vec<_> = (0..SLOTS).map(|_| cache.alloc(l)).collect();
            assert_eq!(cache.kept(), (0, 0));
            for &b in &again {
                cache.dealloc(b, l);
            }
        }
    }
}
