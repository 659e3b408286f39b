//! Reads the table a `ddn run` or `ddn eval` folder holds (results.json) and prints it with
//! each row's per-setting episode counts: `cargo run -p ddn-cli --example read_results -- runs/quick`.

use ddn_metrics::{ResultsTable, Setting};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "runs/quick".to_owned());
    let path = std::path::Path::new(&dir).join("results.json");
    let text = std::fs::read_to_string(&path).map_err(|e| {
        format!(
            "cannot read {} ({e}); make it with `ddn run --preset quick --out {dir}`",
            path.display()
        )
    })?;
    let table: ResultsTable = serde_json::from_str(&text)?;
    print!("{}", table.to_markdown());
    for (name, summary) in &table.rows {
        let counts: Vec<String> = Setting::ALL
            .iter()
            .filter_map(|s| {
                summary
                    .setting(*s)
                    .map(|x| format!("{} {}", s.label(), x.episodes))
            })
            .collect();
        println!("{name}: episodes {}", counts.join(", "));
    }
    Ok(())
}
