//! `prophnet-cli export`: a trained model to an ONNX file (prophnet-onnx), written
//! atomically; an ensemble folder is refused with the command for its members.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use prophnet_forecast::layout::{ensemble_members, is_ensemble_folder, is_model_folder};
use prophnet_onnx::ExportSource;

#[derive(clap::Args)]
pub struct ExportArgs {
    /// A model folder (config.json + model.safetensors), e.g. an AV1 ensemble member
    /// `fixtures/model-av1/members/a-smooth-ft`; default: the shipped AV2 model.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// The ONNX file to write (its folder must exist).
    #[arg(long)]
    out: PathBuf,
}

pub fn export(args: ExportArgs) -> Result<()> {
    crate::check_output_path(&args.out)?;
    let bytes = match &args.checkpoint {
        Some(dir) => {
            if is_ensemble_folder(dir) {
                let members = ensemble_members(dir).map_err(anyhow::Error::msg)?;
                let example = members
                    .first()
                    .map_or_else(|| dir.join("members/NAME"), Clone::clone);
                bail!(
                    "{} is an ensemble of {} models: ONNX holds one network, so export each member (e.g. --checkpoint {}) and average their forecasts as docs/deploy.md describes",
                    dir.display(),
                    members.len(),
                    example.display()
                );
            }
            if !dir.is_dir() {
                bail!("{}: no such model folder", dir.display());
            }
            if !is_model_folder(dir) {
                bail!(
                    "{}: not a model folder (it needs config.json and model.safetensors)",
                    dir.display()
                );
            }
            prophnet_onnx::export_folder(dir).context("cannot export the model")?
        }
        None => {
            let Some(files) = prophnet_forecast::embedded::default_av2_files() else {
                bail!("this build embeds no default AV2 model; pass --checkpoint DIR");
            };
            prophnet_onnx::export(&ExportSource {
                config_json: files.config_json,
                weights: files.weights,
                coverage_json: files.coverage_json,
                origin: files.origin.to_owned(),
            })
            .context("cannot export the embedded default AV2 model")?
        }
    };
    prophnet_data::atomic::write_atomic(&args.out, &bytes)
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    eprintln!(
        "wrote {} ({:.1} MB, ONNX opset {}; inputs and outputs: docs/deploy.md)",
        args.out.display(),
        bytes.len() as f64 / 1e6,
        prophnet_onnx::OPSET
    );
    Ok(())
}
