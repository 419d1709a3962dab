//! `netem` binary: user-space TCP/UDP impairment proxy (see the netem crate).

fn main() -> std::process::ExitCode {
    netem::cli::main()
}
