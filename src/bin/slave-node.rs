//! `slave-node` binary: see the slave-node crate.

fn main() -> std::process::ExitCode {
    slave_node::main()
}
