//! What `pvmap map SEQ --out OUT` does, through the library: `cargo run --release --example
//! map_tum -- SEQ [OUT]`. The shipped ADE20K model labels the keyframes; a checkpoint every
//! 1000 frames; run it again after a kill or Ctrl-C and it goes on from the checkpoint.
use std::sync::atomic::Ordering;

use anyhow::{Context, Result};
use pvmap::core::{Sequence, SequenceOptions};
use pvmap::models::{shipped_ade20k, ADE20K_MAPPING_INPUT_SIZE as SIZE};
use pvmap::run::{CheckpointPolicy, RunOptions, Runner};

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let path = args.next().context("usage: map_tum SEQUENCE [OUT]")?;
    let out = std::path::PathBuf::from(args.next().unwrap_or_else(|| "map_tum_out".into()));
    let sequence = Sequence::open(&path, &SequenceOptions::default())?;
    let segmenter = shipped_ade20k()?.with_input_size([SIZE, SIZE])?;
    let checkpoints = out.join("checkpoint");
    let options = RunOptions {
        resume: checkpoints.join(pvmap::pipeline::CHECKPOINT_FILE).is_file(),
        checkpoints: CheckpointPolicy::every(checkpoints, 1000),
        ..RunOptions::default()
    };
    let runner = Runner::new(sequence, Box::new(segmenter), options)?;
    let stop = runner.stop_flag();
    ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst))?;
    let outcome = runner.run(|p| {
        if p.frame.0 % 100 == 0 {
            eprintln!("frame {} of {}: {:?}", p.frame, p.frames, p.stats.slam);
        }
    })?;
    print!("{}", outcome.write(&out)?.to_markdown());
    Ok(())
}
