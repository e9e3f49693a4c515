//! samtm-service: see `samtm-service --help`.

#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> anyhow::Result<()> {
    samtm_service::cli::main()
}
