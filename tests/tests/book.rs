//! The book's supported-ops table is the frontend's list, no more and no less.

use std::collections::BTreeSet;
use trellis_tests::repo_root;

#[test]
fn supported_ops_table_matches_frontend() {
    let text = std::fs::read_to_string(repo_root().join("book/src/ops.md")).unwrap();
    let listed: BTreeSet<String> = text
        .lines()
        .filter_map(|l| l.strip_prefix("| `"))
        .filter_map(|l| l.split('`').next())
        .map(str::to_string)
        .collect();
    let actual: BTreeSet<String> = trellis_frontend::SUPPORTED_OPS
        .iter()
        .map(|s| s.to_string())
        .collect();
    assert_eq!(listed, actual, "book/src/ops.md and SUPPORTED_OPS disagree");
}
