//! The `comix` command: everything happens in the library's [`comix_deploy::main`].

fn main() -> std::process::ExitCode {
    comix_deploy::main()
}
