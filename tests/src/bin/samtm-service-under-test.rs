//! `samtm-service` built inside samtm-tests, so the end-to-end tests can spawn it
//! (`CARGO_BIN_EXE_*` only names binaries of the test's own package).

fn main() -> anyhow::Result<()> {
    samtm_service::cli::main()
}
