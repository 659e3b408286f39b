//! The demands an object type satisfies, from the bundled dataset:
//! `cargo run -p ddn-dataset --example demands_of -- Mug`.

use ddn_dataset::ObjectType;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let name = std::env::args().nth(1).unwrap_or_else(|| "Mug".to_owned());
    let ty: ObjectType = name
        .parse()
        .map_err(|e| format!("{name:?} is not one of the 109 object types: {e}"))?;
    let ds = ddn_dataset::bundled()?;
    let demands: Vec<&str> = ds
        .demands()
        .iter()
        .filter(|d| d.is_satisfied_by(ty))
        .map(|d| d.text.as_str())
        .collect();
    println!(
        "{name} satisfies {} of {} demands, e.g.:",
        demands.len(),
        ds.demands().len()
    );
    for d in demands.iter().take(8) {
        println!("  {d}");
    }
    Ok(())
}
