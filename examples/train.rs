//! Trains a run config into a run directory (what `vadf train` does):
//! `cargo run --release --example train -- CONFIG RUN_DIR [--resume CHECKPOINT_DIR]`
fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        eprintln!("usage: train CONFIG RUN_DIR [--resume CHECKPOINT_DIR]");
        std::process::exit(2);
    }
    let resume = args
        .iter()
        .position(|a| a == "--resume")
        .and_then(|i| args.get(i + 1))
        .map(std::path::PathBuf::from);
    let run = || -> vadf_api::Result<()> {
        let comp = vadf::Composition::load(std::path::Path::new(&args[0]))?;
        let s = vadf::trainer::train_from_composition(
            &comp,
            std::path::Path::new(&args[1]),
            resume,
            true,
        )?;
        println!(
            "{} steps, final loss {:.4}, val loss {:?}, {:.1} ms/step, checkpoint {:?}",
            s.steps, s.final_loss, s.final_val_loss, s.mean_step_ms, s.last_checkpoint
        );
        Ok(())
    };
    if let Err(e) = run() {
        eprintln!("error: {}", vadf::error_chain(&e));
        std::process::exit(1);
    }
}
