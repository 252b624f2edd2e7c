//! The `comix` command: everything happens in the library's [`comix_deploy::main`].

/// Tensors of an update are freed and allocated again each step; mimalloc keeps their pages
/// (docs/design.md "Speed").
#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    comix_deploy::main()
}
