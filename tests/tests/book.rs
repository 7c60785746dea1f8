//! The book's supported-ops tables are the frontend's lists, no more and no less.

use std::collections::BTreeSet;
use trellis_tests::repo_root;

/// The op names of the table rows (`| \`Name\` | … |`) in `text`.
fn listed(text: &str) -> BTreeSet<String> {
    text.lines()
        .filter_map(|l| l.strip_prefix("| `"))
        .filter_map(|l| l.split('`').next())
        .map(str::to_string)
        .collect()
}

#[test]
fn supported_ops_tables_match_frontend() {
    let text = std::fs::read_to_string(repo_root().join("book/src/ops.md")).unwrap();
    let (default, qonnx) = text
        .split_once("\n## QONNX and FINN-ONNX")
        .expect("ops.md has its QONNX section");
    let set = |ops: &[&str]| ops.iter().map(|s| s.to_string()).collect::<BTreeSet<_>>();
    assert_eq!(
        listed(default),
        set(trellis_frontend::SUPPORTED_OPS),
        "book/src/ops.md and SUPPORTED_OPS disagree"
    );
    assert_eq!(
        listed(qonnx),
        set(&trellis_frontend::qonnx::SUPPORTED),
        "the QONNX table and frontend::qonnx::SUPPORTED disagree"
    );
}
