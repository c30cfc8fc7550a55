//! The counting global allocator of the allocation tests: it forwards to `System` and counts the
//! allocations (and reallocations) of each thread, so that the test harness and tests running in
//! parallel on other threads cannot disturb a count. A test file that says `mod common;` installs
//! it as that test binary's global allocator.
//!
//! `unsafe_code` is denied workspace-wide; it is allowed in this file only because implementing
//! `GlobalAlloc` is unsafe by definition (its methods are `unsafe fn`s forwarding to `System`).
#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

pub struct Counting;

thread_local! {
    // Const-initialised and without destructor: using it never allocates.
    static COUNT: Cell<usize> = const { Cell::new(0) };
}

fn note() {
    COUNT.with(|c| c.set(c.get() + 1));
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        unsafe { System.realloc(ptr, layout, new_size) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Allocations made on this thread so far. Never allocates.
pub fn allocations() -> usize {
    COUNT.with(Cell::get)
}

/// The allocations `f` makes on this thread, and its result.
pub fn allocations_of<T>(f: impl FnOnce() -> T) -> (usize, T) {
    let before = allocations();
    let out = f();
    (allocations() - before, out)
}

/// The allocations `f` makes on this thread.
pub fn allocations_in(f: impl FnOnce()) -> usize {
    allocations_of(f).0
}
