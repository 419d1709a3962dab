//! `slave-node` binary: see the slave-node crate.

// Counts the control thread's allocations for the SUMMARY line (`loop.allocations`).
#[global_allocator]
static ALLOCATOR: teleop_link::alloc_count::CountingAllocator =
    teleop_link::alloc_count::CountingAllocator;

fn main() -> std::process::ExitCode {
    slave_node::main()
}
