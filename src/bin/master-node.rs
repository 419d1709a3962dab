//! `master-node` binary: see the master-node crate.

fn main() -> std::process::ExitCode {
    master_node::main()
}
