//! Replays every committed fuzz input — the minimised corpus of each target
//! (`fuzz/corpus/TARGET/`) and every input that once crashed, hung or ran out of memory
//! (`fuzz/regressions/TARGET/`) — through the same entry the fuzzer drives, on stable
//! Rust. A target without a corpus fails the test: a replay of nothing proves nothing.

use std::path::{Path, PathBuf};

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = match std::fs::read_dir(dir) {
        Ok(rd) => rd.filter_map(|e| e.ok()).map(|e| e.path()).collect(),
        Err(_) => vec![],
    };
    v.retain(|p| p.is_file());
    v.sort();
    v
}

#[test]
fn every_committed_input_replays_without_a_finding() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut failures = vec![];
    let mut summary = vec![];
    for (name, entry) in trellis_fuzz::TARGETS {
        let corpus = files(&root.join("corpus").join(name));
        let regressions = files(&root.join("regressions").join(name));
        assert!(
            !corpus.is_empty(),
            "fuzz target {name} has no committed corpus"
        );
        for path in corpus.iter().chain(&regressions) {
            let bytes = std::fs::read(path).expect("read a corpus file");
            if std::panic::catch_unwind(|| entry(&bytes)).is_err() {
                failures.push(path.display().to_string());
            }
        }
        summary.push(format!("{name}: {} + {}", corpus.len(), regressions.len()));
    }
    eprintln!("replayed (corpus + regressions): {}", summary.join(", "));
    assert!(failures.is_empty(), "inputs with a finding: {failures:#?}");
}
