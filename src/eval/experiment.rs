//! The paper's two simulated experiments as data: which states are recorded for training,
//! which get an online PB update, and which instructions are tried where
//! (`../shared/docs/method.md`, "Experiments to reproduce").

use serde::Serialize;

/// One condition of the room and the arm: an environment state of the scene and a body
/// state. `name` is the trial name ("E0-B1" in the basic experiment, "E3" in the advanced
/// one, whose body never changes).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct State {
    pub name: String,
    pub env: String,
    pub body: String,
}

impl State {
    fn new(name: impl Into<String>, env: impl Into<String>, body: impl Into<String>) -> State {
        State { name: name.into(), env: env.into(), body: body.into() }
    }
}

/// A training trial's condition in the advanced experiment's two factors, as the paper names
/// its periods (Human/None, Bright/Dark). Checked against the scene before every run (a
/// trial is dark when its light level is below 0.5).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Condition {
    pub trial: String,
    pub person: bool,
    pub dark: bool,
}

/// An instruction and the objects it refers to (the metric takes the nearest of them, so
/// "Find the bottles." is right when the line of sight passes through either bottle).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Instruction {
    pub text: String,
    pub targets: Vec<String>,
}

impl Instruction {
    fn new(text: impl Into<String>, targets: &[&str]) -> Instruction {
        Instruction { text: text.into(), targets: targets.iter().map(|t| t.to_string()).collect() }
    }
}

/// One experiment.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Experiment {
    /// "basic" or "advanced".
    pub name: String,
    /// Scene file name under the scenes folder.
    pub scene: String,
    /// One training trial per state.
    pub train: Vec<State>,
    /// States whose online PB update (p from 0, fresh random motion) is traced, each with
    /// the trained states whose p_k the paper says it approaches (itself, for a trained
    /// state; E0/E2/E3 for the new Human/Bright period E8, E7 for the new None/Dark E9).
    pub online: Vec<State>,
    pub online_expect: Vec<Vec<String>>,
    /// States where every variant tries `instructions` (after the online update).
    pub control: Vec<State>,
    pub instructions: Vec<Instruction>,
    /// Whether the paper's ablation is run here (basic): only then does `gaze eval` check
    /// the variants' order. Advanced E8 has 7 instructions, whose means one miss dominates.
    pub ablation: bool,
    /// The state and instructions of the contact sheet (SPNPB = PB+ST).
    pub sequence_state: State,
    pub sequence: Vec<Instruction>,
    /// The training trials' conditions whose arrangement in the PB map the paper reports
    /// (advanced: person × light); empty where the map is read by environment and body
    /// (basic, whose trial names say both).
    pub conditions: Vec<Condition>,
}

/// The five phrasings of the paper's ablation, with `O` for the object.
pub const PHRASINGS: [&str; 5] = ["Look at the O.", "See the O.", "Find the O.", "Check the O.", "Where is the O?"];

/// The basic scene's objects, in the paper's numbering.
pub const BASIC_OBJECTS: [&str; 5] = ["mug", "headphones", "bottle", "tissue box", "clock"];

impl Experiment {
    /// The paper's basic experiment: five objects, E0–E2 × B0/B1.
    pub fn basic() -> Experiment {
        let st = |e: &str, b: &str| State::new(format!("{e}-{b}"), e, b);
        let train = ["E0", "E1", "E2"].iter().flat_map(|e| ["B0", "B1"].map(|b| st(e, b))).collect();
        let ablation = vec![st("E0", "B1"), st("E1", "B0"), st("E2", "B1")];
        let instructions = BASIC_OBJECTS
            .iter()
            .flat_map(|o| PHRASINGS.iter().map(move |p| Instruction::new(p.replace('O', o), &[o])))
            .collect();
        Experiment {
            name: "basic".into(),
            scene: "basic".into(),
            train,
            online_expect: ablation.iter().map(|s| vec![s.name.clone()]).collect(),
            online: ablation.clone(),
            control: ablation,
            instructions,
            ablation: true,
            sequence_state: st("E1", "B0"),
            sequence: vec![
                Instruction::new("Check the clock.", &["clock"]),
                Instruction::new("Where are the headphones?", &["headphones"]),
                Instruction::new("See the tissue box.", &["tissue box"]),
                Instruction::new("Find the mug.", &["mug"]),
                Instruction::new("Look at the bottle.", &["bottle"]),
            ],
            conditions: Vec::new(),
        }
    }

    /// The paper's advanced experiment: a cluttered desk, periods E0–E7 for training, new
    /// periods E8 (Human/Bright) and E9 (None/Dark) for the online update, the seven
    /// instructions in E8. The camera stays mounted at 0° (B0) throughout.
    pub fn advanced() -> Experiment {
        let st = |e: &str| State::new(e, e, "B0");
        let seven = vec![
            Instruction::new("Find the bottles.", &["bottle", "wine bottle"]),
            Instruction::new("See the red chair.", &["red chair"]),
            Instruction::new("Where are my mugs?", &["mug", "coffee cup"]),
            Instruction::new("Check the bookshelf.", &["bookshelf"]),
            Instruction::new("See my hands.", &["hands"]),
            Instruction::new("Watch my monitor.", &["monitor"]),
            Instruction::new("Look at the keyboard and mouse.", &["keyboard", "mouse"]),
        ];
        Experiment {
            name: "advanced".into(),
            scene: "advanced".into(),
            train: (0..8).map(|k| st(&format!("E{k}"))).collect(),
            online: vec![st("E8"), st("E9")],
            online_expect: vec![vec!["E0".into(), "E2".into(), "E3".into()], vec!["E7".into()]],
            control: vec![st("E8")],
            instructions: seven.clone(),
            ablation: false,
            sequence_state: st("E8"),
            sequence: seven,
            conditions: [
                ("E0", true, false),
                ("E1", false, false),
                ("E2", true, false),
                ("E3", true, false),
                ("E4", false, false),
                ("E5", false, false),
                ("E6", true, true),
                ("E7", false, true),
            ]
            .map(|(t, person, dark)| Condition { trial: t.into(), person, dark })
            .into(),
        }
    }

    /// The experiment called `name`.
    pub fn by_name(name: &str) -> Option<Experiment> {
        match name {
            "basic" => Some(Experiment::basic()),
            "advanced" => Some(Experiment::advanced()),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn basic_has_the_papers_shape() {
        let e = Experiment::basic();
        assert_eq!(e.train.len(), 6);
        assert_eq!(e.instructions.len(), 25);
        assert_eq!(e.instructions[4].text, "Where is the mug?");
        assert_eq!(e.instructions[7].text, "Find the headphones.");
        assert!(e.online.iter().all(|s| e.train.contains(s)), "basic online states are trained states");
    }

    #[test]
    fn advanced_online_states_are_new() {
        let e = Experiment::advanced();
        assert_eq!(e.train.len(), 8);
        assert!(e.online.iter().all(|s| !e.train.contains(s)));
        assert_eq!(e.online_expect.len(), e.online.len());
        let names: Vec<&str> = e.train.iter().map(|s| s.name.as_str()).collect();
        assert!(e.online_expect.iter().flatten().all(|n| names.contains(&n.as_str())));
        assert_eq!(e.sequence.len(), 7);
    }
}
