//! The campaign table: one row per target.

use crate::harness::TargetReport;

/// A byte count in B / KiB / MiB / GiB.
pub fn bytes(n: usize) -> String {
    const UNITS: [&str; 4] = ["B", "KiB", "MiB", "GiB"];
    let mut value = n as f64;
    let mut unit = 0;
    while value >= 1024.0 && unit + 1 < UNITS.len() {
        value /= 1024.0;
        unit += 1;
    }
    if unit == 0 { format!("{n} B") } else { format!("{value:.1} {}", UNITS[unit]) }
}

/// The table of `reports` (Markdown, so that it can go into a report as it is).
pub fn table(reports: &[TargetReport]) -> String {
    let mut out = String::from(
        "| target | cases | ok | errors | crashes | hangs | over-alloc | broken | peak alloc (input) | slowest ms | slowest seed | s |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in reports {
        out.push_str(&format!(
            "| {}{} | {} | {} | {} | {} | {} | {} | {} | {} ({}) | {:.1} | {:#018x} | {:.1} |\n",
            r.target,
            if r.stopped { " (stopped)" } else { "" },
            r.cases,
            r.ok,
            r.errors,
            r.crashes,
            r.hangs,
            r.over_allocations,
            r.broken,
            bytes(r.peak_bytes),
            bytes(r.peak_input_bytes),
            r.slowest.as_secs_f64() * 1e3,
            r.slowest_seed,
            r.elapsed.as_secs_f64(),
        ));
    }
    let total: u64 = reports.iter().map(|r| r.cases).sum();
    let failures: u64 =
        reports.iter().map(|r| r.crashes + r.hangs + r.over_allocations + r.broken).sum();
    out.push_str(&format!("\n{total} cases, {failures} failures\n"));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_are_human() {
        assert_eq!(bytes(512), "512 B");
        assert_eq!(bytes(1536), "1.5 KiB");
        assert_eq!(bytes(3 << 20), "3.0 MiB");
    }
}
