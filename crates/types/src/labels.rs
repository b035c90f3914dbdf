//! Label maps: what each class id of a segmentation model means.
//!
//! Every model ships one. Roles, not names, drive the TSDF and the scene graph, so a model
//! trained on CamVid and one trained on the simulator plug into the same map.
//!
//! File format (JSON), class ids contiguous from 0 in channel order:
//!
//! ```json
//! { "classes": [ { "id": 0, "name": "Sky", "color": [128, 128, 128], "role": "sky" } ],
//!   "ignore_id": 11 }
//! ```

use std::path::Path;

use crate::image::Label;

/// What a class is to the mapping and the scene graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Walkable indoor floor.
    Floor,
    /// Ceiling.
    Ceiling,
    /// Wall.
    Wall,
    /// Stairs.
    Stairs,
    /// Door.
    Door,
    /// Window.
    Window,
    /// Furniture and other static objects.
    Furniture,
    /// A person (time-varying).
    Person,
    /// An animal or pet (time-varying).
    Animal,
    /// A robot or other agent (time-varying).
    Agent,
    /// A vehicle.
    Vehicle,
    /// Trees, grass, plants.
    Vegetation,
    /// Outdoor ground: road, pavement, terrain.
    Ground,
    /// Sky (never fused into the map).
    Sky,
    /// Anything else.
    Other,
}

impl Role {
    /// Every role, in declaration order.
    pub const ALL: [Role; 15] = [
        Role::Floor,
        Role::Ceiling,
        Role::Wall,
        Role::Stairs,
        Role::Door,
        Role::Window,
        Role::Furniture,
        Role::Person,
        Role::Animal,
        Role::Agent,
        Role::Vehicle,
        Role::Vegetation,
        Role::Ground,
        Role::Sky,
        Role::Other,
    ];

    /// Moving things: kept out of the static surface, in a short-lived layer with their time.
    pub fn is_time_varying(self) -> bool {
        matches!(self, Role::Person | Role::Animal | Role::Agent)
    }

    /// Building structure: the scene graph's construction layer.
    pub fn is_structure(self) -> bool {
        matches!(self, Role::Floor | Role::Ceiling | Role::Wall | Role::Stairs | Role::Door | Role::Window)
    }

    /// Static objects that become entities of the scene graph.
    pub fn is_object(self) -> bool {
        matches!(self, Role::Furniture | Role::Vehicle | Role::Other)
    }

    /// The role's name as written in label-map files.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Floor => "floor",
            Role::Ceiling => "ceiling",
            Role::Wall => "wall",
            Role::Stairs => "stairs",
            Role::Door => "door",
            Role::Window => "window",
            Role::Furniture => "furniture",
            Role::Person => "person",
            Role::Animal => "animal",
            Role::Agent => "agent",
            Role::Vehicle => "vehicle",
            Role::Vegetation => "vegetation",
            Role::Ground => "ground",
            Role::Sky => "sky",
            Role::Other => "other",
        }
    }
}

impl std::str::FromStr for Role {
    type Err = LabelMapError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Role::ALL.into_iter().find(|r| r.as_str() == s).ok_or_else(|| LabelMapError::UnknownRole(s.to_owned()))
    }
}

/// One class of a label map.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelEntry {
    /// Class id: the network's output channel.
    pub id: u8,
    /// Human-readable name.
    pub name: String,
    /// Display color, RGB.
    pub color: [u8; 3],
    /// What the class is to the map.
    pub role: Role,
}

/// Why a label map is unusable.
#[derive(Debug, thiserror::Error)]
pub enum LabelMapError {
    /// The file could not be read.
    #[error("cannot read label map {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The JSON is malformed or has unknown fields.
    #[error("label map {source_name}: {error}")]
    Json {
        /// Where the text came from.
        source_name: String,
        /// The parse error (with line and column).
        error: serde_json::Error,
    },
    /// No classes.
    #[error("label map {0} has no classes")]
    Empty(String),
    /// Ids are not 0, 1, 2, … in order.
    #[error("label map {source_name}: class at position {position} has id {id}; ids must be 0..{count} in order")]
    NonContiguous {
        /// Where the text came from.
        source_name: String,
        /// Position in the list.
        position: usize,
        /// The id found there.
        id: u8,
        /// Number of classes.
        count: usize,
    },
    /// The ignore id collides with a class.
    #[error("label map {source_name}: ignore_id {id} is also a class id")]
    IgnoreIsClass {
        /// Where the text came from.
        source_name: String,
        /// The ignore id.
        id: u8,
    },
    /// A role name that is not one of [`Role::ALL`].
    #[error("unknown role `{0}`")]
    UnknownRole(String),
}

/// The classes of a model, indexed by id.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelMap {
    /// Classes with ids 0..n in order.
    pub classes: Vec<LabelEntry>,
    /// A label value that marks "no class" in annotations (ignored in training and mIoU).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ignore_id: Option<u8>,
}

impl LabelMap {
    /// Builds and validates a label map.
    pub fn new(classes: Vec<LabelEntry>, ignore_id: Option<u8>) -> Result<Self, LabelMapError> {
        let map = LabelMap { classes, ignore_id };
        map.validate("<in memory>")?;
        Ok(map)
    }

    /// Parses the JSON format; `source_name` names the input in errors (a path, say).
    pub fn from_json_str(text: &str, source_name: &str) -> Result<Self, LabelMapError> {
        let map: LabelMap = serde_json::from_str(text)
            .map_err(|error| LabelMapError::Json { source_name: source_name.to_owned(), error })?;
        map.validate(source_name)?;
        Ok(map)
    }

    /// Reads and parses a label-map file.
    pub fn load(path: &Path) -> Result<Self, LabelMapError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| LabelMapError::Io { path: path.display().to_string(), source })?;
        Self::from_json_str(&text, &path.display().to_string())
    }

    /// The JSON format, pretty-printed.
    pub fn to_json_string(&self) -> String {
        // Serialising plain strings, numbers and enums cannot fail.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    fn validate(&self, source_name: &str) -> Result<(), LabelMapError> {
        if self.classes.is_empty() {
            return Err(LabelMapError::Empty(source_name.to_owned()));
        }
        let count = self.classes.len();
        for (position, c) in self.classes.iter().enumerate() {
            if usize::from(c.id) != position {
                return Err(LabelMapError::NonContiguous {
                    source_name: source_name.to_owned(),
                    position,
                    id: c.id,
                    count,
                });
            }
        }
        if let Some(id) = self.ignore_id.filter(|id| usize::from(*id) < count) {
            return Err(LabelMapError::IgnoreIsClass { source_name: source_name.to_owned(), id });
        }
        Ok(())
    }

    /// Number of classes.
    pub fn len(&self) -> usize {
        self.classes.len()
    }

    /// Always `false` for a validated map.
    pub fn is_empty(&self) -> bool {
        self.classes.is_empty()
    }

    /// The class with this id; `None` for the ignore id or an unknown id.
    pub fn get(&self, label: Label) -> Option<&LabelEntry> {
        self.classes.get(usize::from(label.0))
    }

    /// The role of a class id; `None` for the ignore id or an unknown id.
    pub fn role(&self, label: Label) -> Option<Role> {
        self.get(label).map(|c| c.role)
    }

    /// The display color of a class id; black for the ignore id or an unknown id.
    pub fn color(&self, label: Label) -> [u8; 3] {
        self.get(label).map_or([0, 0, 0], |c| c.color)
    }

    /// The id of the class with this name.
    pub fn id_of(&self, name: &str) -> Option<Label> {
        self.classes.iter().find(|c| c.name == name).map(|c| Label(c.id))
    }

    /// The 11 CamVid classes of the SegNet tutorial (void = 11 ignored), with their usual colors.
    pub fn camvid() -> Self {
        const CLASSES: [(&str, [u8; 3], Role); 11] = [
            ("Sky", [128, 128, 128], Role::Sky),
            ("Building", [128, 0, 0], Role::Wall),
            ("Pole", [192, 192, 128], Role::Other),
            ("Road", [128, 64, 128], Role::Ground),
            ("Pavement", [60, 40, 222], Role::Ground),
            ("Tree", [128, 128, 0], Role::Vegetation),
            ("SignSymbol", [192, 128, 128], Role::Other),
            ("Fence", [64, 64, 128], Role::Other),
            ("Car", [64, 0, 128], Role::Vehicle),
            ("Pedestrian", [64, 64, 0], Role::Person),
            ("Bicyclist", [0, 128, 192], Role::Person),
        ];
        let classes = CLASSES
            .iter()
            .zip(0u8..)
            .map(|(&(name, color, role), id)| LabelEntry { id, name: name.to_owned(), color, role })
            .collect();
        LabelMap { classes, ignore_id: Some(11) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_round_trip() {
        let map = LabelMap::camvid();
        let text = map.to_json_string();
        assert!(text.contains("\"role\": \"vegetation\""));
        let back = LabelMap::from_json_str(&text, "camvid.json").unwrap();
        assert_eq!(back, map);
        assert_eq!(back.len(), 11);
        assert_eq!(back.role(Label(9)), Some(Role::Person));
        assert_eq!(back.role(Label(11)), None);
        assert_eq!(back.color(Label(11)), [0, 0, 0]);
        assert_eq!(back.id_of("Car"), Some(Label(8)));
    }

    #[test]
    fn rejects_bad_maps() {
        let unknown_field = r#"{"classes":[{"id":0,"name":"a","color":[0,0,0],"role":"wall","extra":1}]}"#;
        let e = LabelMap::from_json_str(unknown_field, "x.json").unwrap_err();
        assert!(e.to_string().contains("x.json") && e.to_string().contains("extra"), "{e}");
        let bad_role = r#"{"classes":[{"id":0,"name":"a","color":[0,0,0],"role":"roof"}]}"#;
        assert!(matches!(LabelMap::from_json_str(bad_role, "x"), Err(LabelMapError::Json { .. })));
        let gap = r#"{"classes":[{"id":0,"name":"a","color":[0,0,0],"role":"wall"},{"id":2,"name":"b","color":[0,0,0],"role":"floor"}]}"#;
        assert!(matches!(
            LabelMap::from_json_str(gap, "x"),
            Err(LabelMapError::NonContiguous { position: 1, id: 2, .. })
        ));
        assert!(matches!(LabelMap::from_json_str(r#"{"classes":[]}"#, "x"), Err(LabelMapError::Empty(_))));
        let ignore = r#"{"classes":[{"id":0,"name":"a","color":[0,0,0],"role":"wall"}],"ignore_id":0}"#;
        assert!(matches!(LabelMap::from_json_str(ignore, "x"), Err(LabelMapError::IgnoreIsClass { .. })));
        assert!(LabelMap::from_json_str("{", "x").is_err());
        assert!(matches!(LabelMap::load(Path::new("/nonexistent/labels.json")), Err(LabelMapError::Io { .. })));
    }

    #[test]
    fn roles_parse_and_classify() {
        let mut count = 0;
        for r in Role::ALL {
            assert_eq!(r.as_str().parse::<Role>().unwrap(), r);
            count += 1;
        }
        assert_eq!(count, 15);
        assert!(Role::Person.is_time_varying() && Role::Animal.is_time_varying() && Role::Agent.is_time_varying());
        assert!(!Role::Furniture.is_time_varying());
        assert!(Role::Stairs.is_structure() && !Role::Sky.is_structure());
        assert!(Role::Furniture.is_object());
        assert!("roof".parse::<Role>().is_err());
    }
}
