//! Prints the native environments' reference scores (the table in `scores.rs`).
//! `cargo run --release -p cobimo-env --example reference_scores`

fn main() -> cobimo_env::Result<()> {
    for id in cobimo_env::native_ids() {
        let r = cobimo_env::measure_reference_scores(id, cobimo_env::scores::REFERENCE_EPISODES)?;
        println!("    (\"{id}\", {:?}, {:?}),", r.min, r.max);
    }
    Ok(())
}
