//! The `comix` program, built inside this test crate so its integration tests can start real
//! learner and actor processes (`CARGO_BIN_EXE_comix-e2e`).

fn main() -> std::process::ExitCode {
    comix_deploy::main()
}
