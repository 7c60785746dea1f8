//! Rendering of per-node interpreter times (`trellis run --profile`, `trellis-bench`).

use std::collections::BTreeMap;
use trellis_interp::NodeTime;
use trellis_ir::Graph;

/// Milliseconds per op kind, largest first.
pub fn by_kind(g: &Graph, times: &[NodeTime]) -> Vec<(&'static str, f64)> {
    let mut m: BTreeMap<&'static str, f64> = BTreeMap::new();
    for t in times {
        *m.entry(g.node(t.node).op.kind()).or_default() += t.time.as_secs_f64() * 1e3;
    }
    let mut v: Vec<_> = m.into_iter().collect();
    v.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(b.0)));
    v
}

/// Text lines: time per op kind, then the `top` slowest nodes with their MAC rate.
pub fn render(g: &Graph, times: &[NodeTime], top: usize) -> Vec<String> {
    let total: f64 = times.iter().map(|t| t.time.as_secs_f64() * 1e3).sum();
    let mut lines = vec![format!("profile: {total:.2} ms in {} nodes", times.len())];
    for (kind, ms) in by_kind(g, times) {
        lines.push(format!(
            "  {kind:<20} {ms:9.2} ms  {:5.1} %",
            100.0 * ms / total.max(1e-9)
        ));
    }
    let mut slow: Vec<&NodeTime> = times.iter().collect();
    slow.sort_by_key(|t| std::cmp::Reverse(t.time));
    lines.push(format!("slowest {} nodes:", top.min(slow.len())));
    for t in slow.into_iter().take(top) {
        let node = g.node(t.node);
        let ms = t.time.as_secs_f64() * 1e3;
        let macs = trellis_ir::node_cost(g, t.node).macs;
        let rate = if macs > 0 {
            format!("{:6.1} GMAC/s", macs as f64 / ms / 1e6)
        } else {
            " ".repeat(13)
        };
        lines.push(format!(
            "  {ms:8.3} ms {rate}  {} ({}) -> {}",
            node.name,
            node.op.kind(),
            g.value(node.outputs[0]).ty
        ));
    }
    lines
}
