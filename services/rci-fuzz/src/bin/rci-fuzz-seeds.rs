//! `rci-fuzz-seeds DIR`: write every target's seeds to `DIR/<target>/seed-<n>`, the starting
//! corpus of `scripts/fuzz.sh`.

fn main() -> std::io::Result<()> {
    let Some(dir) = std::env::args().nth(1) else {
        eprintln!("usage: rci-fuzz-seeds DIR");
        std::process::exit(2);
    };
    for &(name, _) in rci_fuzz::TARGETS {
        let d = std::path::Path::new(&dir).join(name);
        std::fs::create_dir_all(&d)?;
        for (i, s) in rci_fuzz::seeds::seeds(name).iter().enumerate() {
            std::fs::write(d.join(format!("seed-{i}")), s)?;
        }
    }
    Ok(())
}
