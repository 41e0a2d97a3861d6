//! Scenes: the room, the desk and the objects around the arm, read from TOML files in
//! `config/scenes/`. Environment states (`E0`, `E1`, …) are variants of one scene that
//! move objects, change the light or bring a person in.
//!
//! The shipped scenes (`basic`, `advanced`) and their textures are also compiled into the
//! binary: a name that is not a file in the scenes folder falls back to them, so that an
//! installed `gaze` works outside the checkout. A file in the folder wins (edit a copy).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use image::RgbaImage;
use nalgebra::Point3;
use serde::Deserialize;

/// Errors reading a scene.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("cannot read scene file {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("scene file {path} is not valid: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("cannot load texture {path}: {message}")]
    Texture { path: PathBuf, message: String },
    #[error("scene '{scene}' has no environment state '{env}'; it has: {known}")]
    UnknownEnv { scene: String, env: String, known: String },
    #[error("no scene named '{0}' (looked for {1}; the built-in scenes are {builtin})", builtin = BUILTIN_SCENES.iter().map(|s| s.0).collect::<Vec<_>>().join(", "))]
    NotFound(String, PathBuf),
}

/// The scenes shipped in `config/scenes/`, compiled in: (name, TOML).
pub const BUILTIN_SCENES: &[(&str, &str)] = &[
    ("basic", include_str!("../../config/scenes/basic.toml")),
    ("advanced", include_str!("../../config/scenes/advanced.toml")),
];

macro_rules! textures {
    ($($name:literal),* $(,)?) => {
        &[$(($name, include_bytes!(concat!("../../config/scenes/textures/", $name)))),*]
    };
}

/// The textures of the shipped scenes, compiled in: (file name, PNG bytes).
const BUILTIN_TEXTURES: &[(&str, &[u8])] = textures![
    "alarm_clock.png",
    "astronaut_photo.png",
    "books.png",
    "bottle.png",
    "bottle2.png",
    "chair.png",
    "clock.png",
    "coffee_photo.png",
    "hands.png",
    "headphones.png",
    "keyboard.png",
    "lamp.png",
    "laptop.png",
    "monitor.png",
    "mouse.png",
    "mug.png",
    "picture.png",
    "plant.png",
    "tissue.png",
];

/// Axis-aligned box, mm.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Aabb {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

/// The room the arm stands in: a box seen from inside. The desk top is at z = 0.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoomSpec {
    pub bounds: Aabb,
    /// Colours of the walls facing +x, −x, +y, −y (the wall at x = max is "+x").
    pub wall_colors: [[u8; 3]; 4],
    pub floor_color: [u8; 3],
    pub ceiling_color: [u8; 3],
}

/// The desk the arm is mounted on.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeskSpec {
    pub bounds: Aabb,
    pub color: [u8; 3],
}

/// How an object's picture stands in the scene.
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Orientation {
    /// Upright, facing the arm's base (most objects).
    #[default]
    Upright,
    /// Lying flat on its support, e.g. a keyboard on the desk.
    Flat,
}

/// One object as the file describes it.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectSpec {
    /// Canonical name, unique in the scene ("mug").
    pub name: String,
    /// Other words for it ("cup", "coffee mug").
    #[serde(default)]
    pub synonyms: Vec<String>,
    /// One-line caption ("a white coffee mug").
    pub caption: String,
    /// Picture file, relative to the scene file's `textures/` folder.
    pub texture: String,
    /// Width and height of the picture in the world, mm (for flat objects: width and depth).
    pub size: [f64; 2],
    /// Default position of the bottom centre (upright) or centre (flat), mm; or a slot name.
    pub at: Placement,
    #[serde(default)]
    pub orientation: Orientation,
    /// Colour multiplier for the texture (e.g. to make a chair red).
    #[serde(default = "one3")]
    pub tint: [f32; 3],
    /// Present only in environment states with a person (e.g. the person's hands).
    #[serde(default)]
    pub with_person: bool,
    /// Groups this object belongs to, usable as words in instructions ("mugs").
    #[serde(default)]
    pub groups: Vec<String>,
}

fn one3() -> [f32; 3] {
    [1.0, 1.0, 1.0]
}

/// Where an object stands: coordinates, or the name of a slot.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(untagged)]
pub enum Placement {
    Point([f64; 3]),
    Slot(String),
}

/// One environment state, as the file describes it.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvSpec {
    /// Light level, 1 = bright daylight, 0.3 = a dim evening room.
    #[serde(default = "one")]
    pub light: f32,
    /// Whether the person (objects with `with_person`) is there.
    #[serde(default)]
    pub person: bool,
    /// Objects moved in this state: name → coordinates or slot.
    #[serde(default)]
    pub place: BTreeMap<String, Placement>,
    /// Free-form description ("Human/Bright, morning").
    #[serde(default)]
    pub description: String,
    /// Whether the first start's bootstrap records this state (default true); false for a
    /// state kept for experiments of rooms never trained on (`gaze eval drift`).
    #[serde(default = "yes")]
    pub bootstrap: bool,
}

fn yes() -> bool {
    true
}

fn one() -> f32 {
    1.0
}

/// A scene file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneSpec {
    pub name: String,
    #[serde(default)]
    pub description: String,
    pub room: RoomSpec,
    pub desk: DeskSpec,
    #[serde(default)]
    pub slots: BTreeMap<String, [f64; 3]>,
    #[serde(rename = "object")]
    pub objects: Vec<ObjectSpec>,
    #[serde(rename = "env")]
    pub envs: BTreeMap<String, EnvSpec>,
}

/// A scene with its textures loaded.
#[derive(Debug, Clone)]
pub struct Scene {
    pub spec: SceneSpec,
    pub textures: Vec<Arc<RgbaImage>>,
    pub source: PathBuf,
}

/// One object placed in one environment state.
#[derive(Debug, Clone)]
pub struct PlacedObject {
    /// Index into `Scene::spec.objects`.
    pub index: usize,
    /// Bottom centre (upright) or centre (flat), mm.
    pub base: Point3<f64>,
    /// The point the experiments aim at: the centre of the picture, mm.
    pub center: Point3<f64>,
}

/// The resolved state of a scene: where everything is, how bright it is.
#[derive(Debug, Clone)]
pub struct EnvState {
    pub env: String,
    pub light: f32,
    pub person: bool,
    pub objects: Vec<PlacedObject>,
}

impl Scene {
    /// Finds a scene by name in `dir` (`<dir>/<name>.toml`), else among the built-in
    /// scenes, or reads a path to a file.
    pub fn open(name_or_path: &str, dir: &Path) -> Result<Scene, SceneError> {
        let p = Path::new(name_or_path);
        let path = if p.extension().is_some_and(|e| e == "toml") {
            p.to_path_buf()
        } else {
            dir.join(format!("{name_or_path}.toml"))
        };
        if !path.exists() {
            if p.extension().is_none() {
                if let Some(scene) = Scene::builtin(name_or_path) {
                    return scene;
                }
            }
            return Err(SceneError::NotFound(name_or_path.to_string(), path));
        }
        Scene::load(&path)
    }

    /// A scene compiled into the binary, by name.
    pub fn builtin(name: &str) -> Option<Result<Scene, SceneError>> {
        let (_, text) = BUILTIN_SCENES.iter().find(|(n, _)| *n == name)?;
        let source = PathBuf::from(format!("(built-in)/{name}.toml"));
        Some(Scene::parse(text, &source, |file| {
            let (_, bytes) = BUILTIN_TEXTURES.iter().find(|(n, _)| *n == file).ok_or_else(|| SceneError::Texture {
                path: PathBuf::from(format!("(built-in)/textures/{file}")),
                message: "not compiled in".into(),
            })?;
            image::load_from_memory(bytes).map_err(|e| SceneError::Texture {
                path: PathBuf::from(format!("(built-in)/textures/{file}")),
                message: e.to_string(),
            })
        }))
    }

    /// Reads a scene file and its textures.
    pub fn load(path: &Path) -> Result<Scene, SceneError> {
        let text = std::fs::read_to_string(path).map_err(|source| SceneError::Read { path: path.into(), source })?;
        let tex_dir = path.parent().unwrap_or(Path::new(".")).join("textures");
        Scene::parse(&text, path, |file| {
            let tp = tex_dir.join(file);
            image::open(&tp).map_err(|e| SceneError::Texture { path: tp.clone(), message: e.to_string() })
        })
    }

    fn parse(
        text: &str,
        path: &Path,
        mut texture: impl FnMut(&str) -> Result<image::DynamicImage, SceneError>,
    ) -> Result<Scene, SceneError> {
        let spec: SceneSpec =
            toml::from_str(text).map_err(|e| SceneError::Parse { path: path.into(), message: e.to_string() })?;
        let mut textures = Vec::with_capacity(spec.objects.len());
        for o in &spec.objects {
            textures.push(Arc::new(texture(&o.texture)?.to_rgba8()));
        }
        let scene = Scene { spec, textures, source: path.into() };
        scene.validate().map_err(|message| SceneError::Parse { path: path.into(), message })?;
        Ok(scene)
    }

    fn validate(&self) -> Result<(), String> {
        let s = &self.spec;
        let mut names = std::collections::HashSet::new();
        for o in &s.objects {
            if !names.insert(o.name.as_str()) {
                return Err(format!("object '{}' appears twice", o.name));
            }
            if !(o.size[0] > 0.0 && o.size[1] > 0.0) {
                return Err(format!("object '{}' needs a positive size", o.name));
            }
            self.resolve(&o.at).map_err(|e| format!("object '{}': {e}", o.name))?;
        }
        for (env, e) in &s.envs {
            if !(0.0..=4.0).contains(&e.light) {
                return Err(format!("env {env}: light {} is outside [0, 4]", e.light));
            }
            for (name, at) in &e.place {
                if !names.contains(name.as_str()) {
                    return Err(format!("env {env} places unknown object '{name}'"));
                }
                self.resolve(at).map_err(|m| format!("env {env}, object '{name}': {m}"))?;
            }
        }
        if s.envs.is_empty() {
            return Err("a scene needs at least one [env.NAME] table".into());
        }
        Ok(())
    }

    fn resolve(&self, at: &Placement) -> Result<Point3<f64>, String> {
        match at {
            Placement::Point(p) => Ok(Point3::new(p[0], p[1], p[2])),
            Placement::Slot(s) => self
                .spec
                .slots
                .get(s)
                .map(|p| Point3::new(p[0], p[1], p[2]))
                .ok_or_else(|| format!("no slot named '{s}'")),
        }
    }

    /// Names of the environment states, sorted.
    pub fn env_names(&self) -> Vec<String> {
        self.spec.envs.keys().cloned().collect()
    }

    /// The environment states the bootstrap records (`bootstrap`, true unless set false).
    pub fn bootstrap_env_names(&self) -> Vec<String> {
        self.spec.envs.iter().filter(|(_, e)| e.bootstrap).map(|(k, _)| k.clone()).collect()
    }

    /// Resolves an environment state.
    pub fn env(&self, env: &str) -> Result<EnvState, SceneError> {
        let e = self.spec.envs.get(env).ok_or_else(|| SceneError::UnknownEnv {
            scene: self.spec.name.clone(),
            env: env.to_string(),
            known: self.env_names().join(", "),
        })?;
        let mut objects = Vec::new();
        for (index, o) in self.spec.objects.iter().enumerate() {
            if o.with_person && !e.person {
                continue;
            }
            let at = e.place.get(&o.name).unwrap_or(&o.at);
            let base = self.resolve(at).expect("validated at load");
            let center = match o.orientation {
                Orientation::Upright => base + nalgebra::Vector3::new(0.0, 0.0, o.size[1] / 2.0),
                Orientation::Flat => base,
            };
            objects.push(PlacedObject { index, base, center });
        }
        Ok(EnvState { env: env.to_string(), light: e.light, person: e.person, objects })
    }

    /// Canonical object names in file order.
    pub fn object_names(&self) -> Vec<String> {
        self.spec.objects.iter().map(|o| o.name.clone()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_built_in_scenes_are_the_shipped_files() {
        let dir = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenes"));
        for (name, _) in BUILTIN_SCENES {
            let file = Scene::load(&dir.join(format!("{name}.toml"))).unwrap();
            let built = Scene::builtin(name).unwrap().unwrap();
            assert_eq!(file.object_names(), built.object_names());
            assert_eq!(file.env_names(), built.env_names());
            for (a, b) in file.textures.iter().zip(&built.textures) {
                assert_eq!(a.as_raw(), b.as_raw(), "{name}");
            }
        }
        // Every picture in the folder is compiled in (a new scene's textures too).
        for e in std::fs::read_dir(dir.join("textures")).unwrap().flatten() {
            let n = e.file_name().to_string_lossy().into_owned();
            if n.ends_with(".png") {
                assert!(BUILTIN_TEXTURES.iter().any(|(t, _)| *t == n), "{n} is not in BUILTIN_TEXTURES");
            }
        }
        // A name that is no file falls back to the built-in scene; a file wins.
        let s = Scene::open("basic", Path::new("/nonexistent")).unwrap();
        assert!(s.source.starts_with("(built-in)"));
        assert!(matches!(Scene::open("kitchen", Path::new("/nonexistent")), Err(SceneError::NotFound(..))));
    }
}
