//! Named views (`<model.dir>/presets/`): a name, the commanded and measured joints, the
//! PB and model at that time, and a JPEG thumbnail. `presets.json` is replaced atomically
//! (`store::write_atomic`) after each change, thumbnails are written before the record that
//! names them, so a crash leaves the old list or the new one; a damaged list is moved aside
//! and the daemon starts with none.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use axum::body::Bytes;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::arm::N_CONTROLLED;
use crate::service::motion::instruction::preset_key;
use crate::service::ServiceError;

/// Most presets kept; one more answers 429.
pub const MAX_PRESETS: usize = 100;

/// A named view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Preset {
    /// The name as given.
    pub name: String,
    /// Joints 1–4 sent to the arm, deg.
    pub commanded: [f64; N_CONTROLLED],
    /// All six joints as measured when it was saved, deg.
    pub measured: [f64; 6],
    /// The parametric bias p at that time.
    pub pb: Vec<f32>,
    /// The active model at that time.
    pub model: Option<String>,
    /// When it was saved (or last renamed), Unix seconds.
    pub saved_at: f64,
    /// The view when it was saved.
    pub thumbnail_url: String,
}

/// A preset as stored: with its thumbnail's file name.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Stored {
    #[serde(flatten)]
    preset: Preset,
    thumbnail_file: String,
}

#[derive(Debug, Default, Clone, Serialize, Deserialize)]
struct PresetFile {
    presets: Vec<Stored>,
    next_thumbnail: u64,
}

impl PresetFile {
    fn find(&self, name: &str) -> Option<usize> {
        let key = preset_key(name);
        self.presets.iter().position(|p| preset_key(&p.preset.name) == key)
    }
}

/// The presets and their thumbnails.
#[derive(Debug)]
pub struct Presets {
    dir: PathBuf,
    inner: Mutex<PresetFile>,
}

/// `name` as one URL path segment: letters, digits, '-' and '_' as they are, every other
/// byte percent-encoded.
pub fn url_segment(name: &str) -> String {
    name.bytes()
        .map(|b| {
            if b.is_ascii_alphanumeric() || b == b'-' || b == b'_' {
                (b as char).to_string()
            } else {
                format!("%{b:02X}")
            }
        })
        .collect()
}

fn thumbnail_url(name: &str) -> String {
    format!("/api/v1/presets/{}/thumbnail.jpg", url_segment(name))
}

impl Presets {
    /// Opens (or starts) the presets in `dir`, removing the temporary files interrupted
    /// writes left there.
    pub fn open(dir: &Path) -> Presets {
        crate::store::quarantine::clear_atomic_temps(dir);
        let mut inner: PresetFile =
            crate::store::read_json_or_set_aside(&dir.join("presets.json")).ok().flatten().unwrap_or_default();
        inner.presets.iter_mut().for_each(|p| p.preset.thumbnail_url = thumbnail_url(&p.preset.name));
        Presets { dir: dir.to_path_buf(), inner: Mutex::new(inner) }
    }

    fn write(&self, f: &PresetFile) -> Result<(), ServiceError> {
        std::fs::create_dir_all(&self.dir)
            .map_err(|e| ServiceError::Internal(format!("creating {}: {e}", self.dir.display())))?;
        let bytes = serde_json::to_vec_pretty(f).expect("serializes");
        crate::store::write_atomic(&self.dir.join("presets.json"), &bytes)
            .map_err(|e| ServiceError::Internal(format!("storing the presets: {e}")))
    }

    /// Every preset, in the order they were saved.
    pub fn list(&self) -> Vec<Preset> {
        self.inner.lock().expect("presets").presets.iter().map(|p| p.preset.clone()).collect()
    }

    /// The names, for the instruction layer.
    pub fn names(&self) -> Vec<String> {
        self.inner.lock().expect("presets").presets.iter().map(|p| p.preset.name.clone()).collect()
    }

    fn unknown(f: &PresetFile, name: &str) -> ServiceError {
        let known: Vec<String> = f.presets.iter().map(|p| format!("\"{}\"", p.preset.name)).collect();
        ServiceError::NotFound(if known.is_empty() {
            format!("there is no preset \"{name}\"; none are saved yet (POST /api/v1/presets {{\"name\": …}})")
        } else {
            format!("there is no preset \"{name}\"; the presets are {}", known.join(", "))
        })
    }

    /// The preset called `name` (matched by its words, any case).
    pub fn get(&self, name: &str) -> Result<Preset, ServiceError> {
        let f = self.inner.lock().expect("presets");
        f.find(name).map(|i| f.presets[i].preset.clone()).ok_or_else(|| Self::unknown(&f, name))
    }

    /// A preset's thumbnail.
    pub fn thumbnail(&self, name: &str) -> Result<Bytes, ServiceError> {
        let (file, name) = {
            let f = self.inner.lock().expect("presets");
            let i = f.find(name).ok_or_else(|| Self::unknown(&f, name))?;
            (f.presets[i].thumbnail_file.clone(), f.presets[i].preset.name.clone())
        };
        std::fs::read(self.dir.join(file))
            .map(Bytes::from)
            .map_err(|e| ServiceError::NotFound(format!("the thumbnail of preset \"{name}\" is gone ({e})")))
    }

    /// Saves (or replaces) a preset; `preset.name` is already checked. Returns it and
    /// whether it replaced one.
    pub fn save(&self, mut preset: Preset, jpeg: &[u8]) -> Result<(Preset, bool), ServiceError> {
        let mut f = self.inner.lock().expect("presets");
        let existing = f.find(&preset.name);
        if existing.is_none() && f.presets.len() >= MAX_PRESETS {
            return Err(ServiceError::TooMany(format!(
                "{MAX_PRESETS} presets are saved, the most kept; delete one first (DELETE /api/v1/presets/{{name}})"
            )));
        }
        std::fs::create_dir_all(&self.dir)
            .map_err(|e| ServiceError::Internal(format!("creating {}: {e}", self.dir.display())))?;
        let mut next = f.clone();
        next.next_thumbnail += 1;
        let thumbnail_file = format!("thumb-{}.jpg", next.next_thumbnail);
        preset.thumbnail_url = thumbnail_url(&preset.name);
        crate::store::write_atomic(&self.dir.join(&thumbnail_file), jpeg)
            .map_err(|e| ServiceError::Internal(format!("storing the thumbnail: {e}")))?;
        let stored = Stored { preset: preset.clone(), thumbnail_file };
        let old = match existing {
            Some(i) => Some(std::mem::replace(&mut next.presets[i], stored)),
            None => {
                next.presets.push(stored);
                None
            }
        };
        self.write(&next)?;
        *f = next;
        if let Some(old) = &old {
            let _ = std::fs::remove_file(self.dir.join(&old.thumbnail_file));
        }
        Ok((preset, old.is_some()))
    }

    /// Renames a preset; `to` is already checked.
    pub fn rename(&self, from: &str, to: &str) -> Result<Preset, ServiceError> {
        let mut f = self.inner.lock().expect("presets");
        let i = f.find(from).ok_or_else(|| Self::unknown(&f, from))?;
        if f.find(to).is_some_and(|j| j != i) {
            return Err(ServiceError::Conflict(format!(
                "a preset called \"{to}\" exists already; delete or rename it first"
            )));
        }
        let mut next = f.clone();
        next.presets[i].preset.name = to.to_string();
        next.presets[i].preset.thumbnail_url = thumbnail_url(to);
        next.presets[i].preset.saved_at = crate::service::jobs::unix_now();
        self.write(&next)?;
        *f = next;
        Ok(f.presets[i].preset.clone())
    }

    /// Deletes a preset.
    pub fn delete(&self, name: &str) -> Result<Preset, ServiceError> {
        let mut f = self.inner.lock().expect("presets");
        let i = f.find(name).ok_or_else(|| Self::unknown(&f, name))?;
        let mut next = f.clone();
        let gone = next.presets.remove(i);
        self.write(&next)?;
        *f = next;
        let _ = std::fs::remove_file(self.dir.join(&gone.thumbnail_file));
        Ok(gone.preset)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn preset(name: &str) -> Preset {
        Preset {
            name: name.into(),
            commanded: [1.0, 2.0, 3.0, 4.0],
            measured: [1.0; 6],
            pb: vec![0.1, 0.2],
            model: Some("m".into()),
            saved_at: 1.0,
            thumbnail_url: String::new(),
        }
    }

    #[test]
    fn presets_survive_a_reopen_and_match_by_words() {
        let dir = tempfile::tempdir().unwrap();
        let p = Presets::open(dir.path());
        p.save(preset("Front Door"), b"jpeg1").unwrap();
        p.save(preset("desk"), b"jpeg2").unwrap();
        let (_, replaced) = p.save(preset("front  door"), b"jpeg3").unwrap();
        assert!(replaced);
        let p = Presets::open(dir.path());
        assert_eq!(p.names(), vec!["front  door".to_string(), "desk".into()]);
        assert_eq!(&p.thumbnail("FRONT DOOR").unwrap()[..], b"jpeg3");
        p.rename("desk", "Desk 2").unwrap();
        assert!(matches!(p.rename("desk 2", "front door"), Err(ServiceError::Conflict(_))));
        p.delete("front door").unwrap();
        let err = p.get("door").unwrap_err().to_string();
        assert!(err.contains("\"Desk 2\""), "{err}");
        // Only the remaining thumbnail is on disk.
        let jpgs = std::fs::read_dir(dir.path())
            .unwrap()
            .filter(|e| e.as_ref().unwrap().path().extension().is_some_and(|x| x == "jpg"))
            .count();
        assert_eq!(jpgs, 1);
    }

    #[test]
    fn a_damaged_list_is_moved_aside() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("presets.json"), b"{not json").unwrap();
        let p = Presets::open(dir.path());
        assert!(p.list().is_empty());
        assert!(std::fs::read_dir(dir.path()).unwrap().any(|e| e
            .unwrap()
            .file_name()
            .to_string_lossy()
            .starts_with("presets.json.damaged")));
    }
}
