//! Scene-graph files: chiro JSON ([`chiro`]), Spark-DSG JSON ([`spark`], what Hydra writes)
//! and Matterport3D `.house` ([`mp3d`]; levels, regions, portals, categories and objects, not
//! the mesh records), each read and written.
//!
//! A graph read from a file lists everything in its change set as added, so a consumer that
//! drains it publishes the whole graph once.

pub mod chiro;
pub mod mp3d;
pub mod spark;

use std::path::Path;

use crate::{HsgError, SceneGraph};

/// A scene-graph file format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Format {
    /// chiro's own JSON.
    Chiro,
    /// Spark-DSG JSON (Hydra).
    SparkDsg,
    /// Matterport3D `.house` (levels, regions, portals, categories and objects; see
    /// [`mp3d::to_string`] for what a chiro graph writes as).
    Mp3dHouse,
}

impl std::str::FromStr for Format {
    type Err = HsgError;
    fn from_str(s: &str) -> Result<Self, HsgError> {
        match s {
            "chiro" => Ok(Format::Chiro),
            "spark-dsg" | "spark" | "dsg" => Ok(Format::SparkDsg),
            "mp3d-house" | "house" | "mp3d" => Ok(Format::Mp3dHouse),
            _ => Err(HsgError::Parse {
                file: "<format>".into(),
                line: 0,
                field: "format".into(),
                why: format!("`{s}` is not one of chiro, spark-dsg, mp3d-house"),
            }),
        }
    }
}

impl Format {
    /// The format of a file, from its content where it decides and its extension otherwise:
    /// `ASCII` first line → `.house`; a JSON object with `"format": "chiro-hsg"` → chiro;
    /// other JSON with `nodes` and `edges` → Spark-DSG.
    pub fn detect(path: &Path, text: &str) -> Option<Format> {
        let head = text.trim_start();
        if head.starts_with("ASCII") {
            return Some(Format::Mp3dHouse);
        }
        if head.starts_with('{') {
            let prefix: String = head.chars().take(4096).collect();
            if prefix.contains(&format!("\"format\": \"{}\"", chiro::FORMAT_TAG))
                || prefix.contains(&format!("\"format\":\"{}\"", chiro::FORMAT_TAG))
            {
                return Some(Format::Chiro);
            }
            if prefix.contains("\"nodes\"") || prefix.contains("\"edges\"") || prefix.contains("SPARK_DSG") {
                return Some(Format::SparkDsg);
            }
        }
        Self::from_extension(path)
    }

    /// The format for writing to a path: `.house` → mp3d, `*dsg*.json`/`.dsg.json` → Spark-DSG,
    /// `.json` → chiro.
    pub fn from_extension(path: &Path) -> Option<Format> {
        let name = path.file_name()?.to_str()?.to_ascii_lowercase();
        if name.ends_with(".house") {
            Some(Format::Mp3dHouse)
        } else if name.ends_with(".json") && (name.contains("dsg") || name.contains("spark")) {
            Some(Format::SparkDsg)
        } else if name.ends_with(".json") {
            Some(Format::Chiro)
        } else {
            None
        }
    }
}

/// Reads a graph from text in the given format; `file` names the input in errors.
pub fn from_str(text: &str, format: Format, file: &str) -> Result<SceneGraph, HsgError> {
    match format {
        Format::Chiro => chiro::from_str(text, file),
        Format::SparkDsg => spark::from_str(text, file),
        Format::Mp3dHouse => mp3d::from_str(text, file),
    }
}

/// Writes a graph as text in the given format.
pub fn to_string(g: &SceneGraph, format: Format) -> Result<String, HsgError> {
    match format {
        Format::Chiro => Ok(chiro::to_string(g)),
        Format::SparkDsg => spark::to_string(g),
        Format::Mp3dHouse => Ok(mp3d::to_string(g)),
    }
}

/// Reads a graph file; the format is detected from content and extension unless given.
pub fn read_file(path: &Path, format: Option<Format>) -> Result<(SceneGraph, Format), HsgError> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| HsgError::Io { file: file.clone(), source })?;
    let format = match format.or_else(|| Format::detect(path, &text)) {
        Some(f) => f,
        None => {
            return Err(HsgError::Parse {
                file,
                line: 0,
                field: "format".into(),
                why: "cannot tell the format (give --from chiro|spark-dsg|mp3d-house)".into(),
            });
        }
    };
    Ok((from_str(&text, format, &file)?, format))
}

/// Writes a graph file.
pub fn write_file(g: &SceneGraph, path: &Path, format: Format) -> Result<(), HsgError> {
    let text = to_string(g, format)?;
    std::fs::write(path, text).map_err(|source| HsgError::Io { file: path.display().to_string(), source })
}

/// A serde_json error as a parse error with its line.
pub(crate) fn json_error(file: &str, e: &serde_json::Error) -> HsgError {
    HsgError::Parse {
        file: file.to_owned(),
        line: e.line(),
        field: format!("column {}", e.column()),
        why: e.to_string(),
    }
}
