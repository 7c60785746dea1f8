//! Writes the small network `quantized_json` applies records to (`trellis_fuzz::graph::small_cnn`)
//! to the ONNX file named on the command line, so `fuzz/run.sh` can quantise it into seed
//! records for every scheme.

fn main() {
    let Some(path) = std::env::args_os().nth(1) else {
        eprintln!("usage: fuzz-seed-model OUT.onnx");
        std::process::exit(2);
    };
    if let Err(e) = std::fs::write(&path, trellis_fuzz::graph::small_cnn()) {
        eprintln!(
            "cannot write {}: {e}",
            std::path::Path::new(&path).display()
        );
        std::process::exit(2);
    }
}
