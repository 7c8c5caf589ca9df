//! Pictures on disk: the SVG the CLI draws, written as SVG or rasterised to PNG with
//! resvg (the same picture; text in the system's fonts), atomically.

use std::path::Path;
use std::sync::{Arc, OnceLock};

use anyhow::{bail, Context, Result};
use resvg::{tiny_skia, usvg};

/// A picture format chosen by a file extension or a `--format` flag.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    Svg,
    Png,
}

impl Format {
    /// From a file name: `.svg` or `.png`.
    pub fn of_path(path: &Path) -> Result<Self> {
        match path.extension().and_then(|e| e.to_str()) {
            Some("svg") => Ok(Format::Svg),
            Some("png") => Ok(Format::Png),
            _ => bail!("{}: a picture is an .svg or a .png file", path.display()),
        }
    }

    pub fn extension(self) -> &'static str {
        match self {
            Format::Svg => "svg",
            Format::Png => "png",
        }
    }
}

/// The system's fonts, loaded once.
fn fonts() -> Arc<usvg::fontdb::Database> {
    static FONTS: OnceLock<Arc<usvg::fontdb::Database>> = OnceLock::new();
    FONTS
        .get_or_init(|| {
            let mut fonts = usvg::fontdb::Database::new();
            fonts.load_system_fonts();
            // Generic families (the pictures ask for sans-serif) default to fonts a
            // Linux machine rarely has; point them at one that is installed.
            if let Some(family) = installed_family(&fonts) {
                fonts.set_sans_serif_family(family.clone());
                fonts.set_serif_family(family.clone());
                fonts.set_monospace_family(family);
            }
            Arc::new(fonts)
        })
        .clone()
}

/// DejaVu Sans, Liberation Sans or Noto Sans when installed, else any family.
fn installed_family(fonts: &usvg::fontdb::Database) -> Option<String> {
    let families: Vec<String> = fonts
        .faces()
        .flat_map(|face| face.families.iter().map(|(name, _)| name.clone()))
        .collect();
    ["DejaVu Sans", "Liberation Sans", "Noto Sans"]
        .iter()
        .find(|want| families.iter().any(|f| f == *want))
        .map(|f| f.to_string())
        .or_else(|| families.first().cloned())
}

/// Rasterises an SVG document to PNG bytes at its own size.
pub fn svg_to_png(svg: &str) -> Result<Vec<u8>> {
    let fonts = fonts();
    let options = usvg::Options {
        font_family: installed_family(&fonts).unwrap_or_else(|| "sans-serif".into()),
        fontdb: fonts,
        ..usvg::Options::default()
    };
    let tree = usvg::Tree::from_str(svg, &options).context("cannot parse the picture's SVG")?;
    let size = tree.size().to_int_size();
    let mut pixmap =
        tiny_skia::Pixmap::new(size.width(), size.height()).context("the picture has no area")?;
    resvg::render(&tree, tiny_skia::Transform::default(), &mut pixmap.as_mut());
    pixmap.encode_png().context("cannot encode the PNG")
}

/// Writes `svg` to `path` as `format` (atomically).
pub fn write(path: &Path, svg: &str, format: Format) -> Result<()> {
    let bytes = match format {
        Format::Svg => svg.as_bytes().to_vec(),
        Format::Png => svg_to_png(svg)?,
    };
    prophnet_data::atomic::write_atomic(path, &bytes)
        .with_context(|| format!("cannot write {}", path.display()))
}
