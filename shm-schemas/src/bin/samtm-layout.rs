//! Prints the samtm wire layout as JSON (for the Python client and other peers).

fn main() {
    println!("{}", samtm_shm_schemas::layout::layout_json());
}
