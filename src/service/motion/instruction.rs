//! The instruction layer: what a sentence asks for before anything asks the VLM.
//!
//! Every interface (`POST /look`, the chat bots, the MQTT "Instruction" entity) sends its
//! text through [`parse`]. A small grammar, matched against the whole instruction (case,
//! surrounding punctuation and a leading "please" aside), recognizes:
//!
//! | form | examples | meaning |
//! |---|---|---|
//! | relative move | "left", "more to the right", "a little up", "a lot more to the left", "tilt down", "look higher" | turn the view by a [`Step`] in the picture's direction |
//! | back | "back", "go back", "previous view", "undo" | the view before the last one (a bounded history) |
//! | again | "again", "look again", "repeat" | the last instruction once more |
//! | save a preset | "save this view as door", "remember this view as desk", "save as door" | store the current view under that name |
//! | a preset | "door", "look at door", "go to the door", "show me door" | the stored view, when the name is exactly a preset's |
//! | a watch | "tell me when someone is at the desk", "let me know when the door opens" | a watch (`service::schedule::watches`) looking for what follows "when" |
//! | a memory question | "where did you last see my keys?", "when did you last see the mug", "when was the mug last on the desk?", "where was the remote last seen" | a query of the visual memory ([`memory_question`], `service::memory`): when and where it was last seen |
//!
//! Anything else goes to the VLM unchanged. A relative word inside a longer sentence ("the
//! left speaker", "look up at the clock") is not a relative move: the grammar must match
//! the whole instruction. No language model is involved.

/// How far a relative move turns the view, degrees of the camera's view direction.
pub const STEP_SMALL_DEG: f64 = 5.0;
/// See [`STEP_SMALL_DEG`].
pub const STEP_NORMAL_DEG: f64 = 10.0;
/// See [`STEP_SMALL_DEG`].
pub const STEP_LARGE_DEG: f64 = 20.0;

/// Longest preset name, characters.
pub const MAX_PRESET_NAME: usize = 40;

/// A direction in the picture.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    Left,
    Right,
    Up,
    Down,
}

impl Direction {
    pub fn as_str(self) -> &'static str {
        match self {
            Direction::Left => "left",
            Direction::Right => "right",
            Direction::Up => "up",
            Direction::Down => "down",
        }
    }
}

/// How far: "a little" (small), plain (normal), "a lot" (large).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Step {
    Small,
    Normal,
    Large,
}

impl Step {
    /// The turn of the view direction, degrees.
    pub fn degrees(self) -> f64 {
        match self {
            Step::Small => STEP_SMALL_DEG,
            Step::Normal => STEP_NORMAL_DEG,
            Step::Large => STEP_LARGE_DEG,
        }
    }
    pub fn as_str(self) -> &'static str {
        match self {
            Step::Small => "small",
            Step::Normal => "normal",
            Step::Large => "large",
        }
    }
}

/// What an instruction asks for.
#[derive(Debug, Clone, PartialEq)]
pub enum Parsed {
    /// Ask the VLM where the text points (the text as given, trimmed).
    Look(String),
    /// Turn the view.
    Relative(Direction, Step),
    /// The previous view.
    Back,
    /// The last instruction again.
    Again,
    /// Store the current view under this name (as typed, trimmed).
    SavePreset(String),
    /// Go to this preset (its stored name).
    Preset(String),
    /// "Tell me when …": a watch whose view and condition are this text.
    Watch(String),
}

/// Why an instruction that matched the grammar cannot be carried out as written.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParseError {
    #[error("say what to call this view, e.g. \"save this view as door\"")]
    NoName,
    #[error("say what to watch for, e.g. \"tell me when someone is at the desk\"")]
    NoCondition,
    #[error("a preset name has at most {MAX_PRESET_NAME} characters; \"{0}…\" is longer")]
    NameTooLong(String),
    #[error(
        "a preset name is letters, digits, spaces, '-' and '_' (and does not start with one of those words: back, \
         again, left, right, up, down): \"{0}\""
    )]
    BadName(String),
}

/// The words of `text`, lowercased, with punctuation around them and a leading/trailing
/// "please" dropped.
fn words(text: &str) -> Vec<String> {
    let mut w: Vec<String> = text
        .split_whitespace()
        .map(|t| t.trim_matches(|c: char| !c.is_alphanumeric()).to_lowercase())
        .filter(|t| !t.is_empty())
        .collect();
    while w.first().is_some_and(|t| t == "please") {
        w.remove(0);
    }
    while w.last().is_some_and(|t| t == "please") {
        w.pop();
    }
    w
}

/// Removes `prefix` (a sequence of words) from the front of `w` if it is there.
fn strip<'a>(w: &'a [String], prefix: &[&str]) -> Option<&'a [String]> {
    (w.len() >= prefix.len() && w.iter().zip(prefix).all(|(a, b)| a == b)).then(|| &w[prefix.len()..])
}

fn strip_any<'a>(w: &'a [String], prefixes: &[&[&str]]) -> &'a [String] {
    prefixes.iter().find_map(|p| strip(w, p)).unwrap_or(w)
}

fn relative(w: &[String]) -> Option<(Direction, Step)> {
    let mut w = strip_any(w, &[&["turn"], &["look"], &["pan"], &["tilt"], &["move"], &["go"], &["aim"]]);
    let mut step = Step::Normal;
    for (p, s) in [
        (&["a", "little", "bit"][..], Step::Small),
        (&["a", "little"][..], Step::Small),
        (&["a", "bit"][..], Step::Small),
        (&["slightly"][..], Step::Small),
        (&["a", "tad"][..], Step::Small),
        (&["a", "lot"][..], Step::Large),
        (&["much"][..], Step::Large),
        (&["way"][..], Step::Large),
        (&["far"][..], Step::Large),
    ] {
        if let Some(rest) = strip(w, p) {
            w = rest;
            step = s;
            break;
        }
    }
    let w = strip_any(w, &[&["more"], &["further"]]);
    let w = strip_any(w, &[&["to", "the"], &["towards", "the"], &["toward", "the"]]);
    let (dir, rest) = w.split_first()?;
    let dir = match dir.as_str() {
        "left" => Direction::Left,
        "right" => Direction::Right,
        "up" | "higher" | "upward" | "upwards" => Direction::Up,
        "down" | "lower" | "downward" | "downwards" => Direction::Down,
        _ => return None,
    };
    // Trailing size words: "left a little", "up a lot".
    let step = match rest.iter().map(String::as_str).collect::<Vec<_>>().as_slice() {
        [] => step,
        ["a", "little"] | ["a", "bit"] | ["a", "little", "bit"] | ["slightly"] => Step::Small,
        ["a", "lot"] | ["more"] => Step::Large,
        _ => return None,
    };
    Some((dir, step))
}

/// Whether `text` holds a control character (a newline, a tab, an escape, NUL, …): no
/// instruction may (`POST /look`), nor a watch's instruction or condition, nor a patrol's
/// stop. The one check of all of them.
pub fn has_control(text: &str) -> bool {
    text.chars().any(char::is_control)
}

/// The key a preset name is matched by: its words, lowercased, single-spaced.
pub fn preset_key(name: &str) -> String {
    words(name).join(" ")
}

/// Checks a preset name (as typed) and returns it trimmed.
pub fn check_preset_name(name: &str) -> Result<String, ParseError> {
    let n = name.trim();
    if preset_key(n).is_empty() {
        return Err(ParseError::NoName);
    }
    if n.chars().count() > MAX_PRESET_NAME {
        return Err(ParseError::NameTooLong(n.chars().take(MAX_PRESET_NAME).collect()));
    }
    let chars_ok = n.chars().all(|c| c.is_alphanumeric() || c == ' ' || c == '-' || c == '_');
    // A name that would read as another form of the grammar could never be reached.
    let key = preset_key(n);
    let shadowed = relative(&words(n)).is_some() || matches!(key.as_str(), "back" | "again" | "undo" | "repeat");
    if !chars_ok || shadowed {
        return Err(ParseError::BadName(n.chars().take(MAX_PRESET_NAME).collect()));
    }
    Ok(n.to_string())
}

/// The words of `text` as typed (case and inner punctuation kept) that [`words`] counts as
/// its `skip`-th to `skip + take`-th, without the quotes and full stop around them.
fn typed_tail(text: &str, skip: usize, take: usize) -> String {
    let norm = |t: &str| t.trim_matches(|c: char| !c.is_alphanumeric()).to_lowercase();
    let mut tokens: Vec<&str> = text.split_whitespace().collect();
    // `words` drops a leading "please" (and tokens without a letter or digit before it).
    while tokens.first().is_some_and(|t| norm(t) == "please" || norm(t).is_empty()) {
        tokens.remove(0);
    }
    let (mut seen, mut out) = (0, Vec::new());
    for t in tokens {
        let counts = !norm(t).is_empty();
        // A word of the name, or punctuation between two of its words ("a - b").
        let inside = if counts { seen >= skip && seen < skip + take } else { seen > skip && seen < skip + take };
        if inside {
            out.push(t);
        }
        seen += usize::from(counts);
    }
    out.join(" ")
        .trim_matches(|c: char| matches!(c, '"' | '\'' | '“' | '”' | '‘' | '’' | '.' | '!' | '?' | ','))
        .to_string()
}

/// The question's subject when `text` asks the visual memory when or where something was
/// last seen ("where did you last see my keys?" → "my keys", "when was the mug last on the
/// desk?" → "the mug on the desk"); `None` for any other text. `service::ops::instruct`
/// asks this before [`parse`].
pub fn memory_question(text: &str) -> Option<String> {
    let w = words(text);
    let n = w.len();
    let tail = |skip: usize| -> Option<String> {
        let mut take = n.checked_sub(skip)?;
        // "where did you see my keys last"
        if take > 0 && w[n - 1] == "last" {
            take -= 1;
        }
        let t = typed_tail(text, skip, take);
        (!t.is_empty()).then_some(t)
    };
    for p in [
        &["where", "did", "you", "last", "see"][..],
        &["when", "did", "you", "last", "see"][..],
        &["where", "have", "you", "last", "seen"][..],
        &["when", "have", "you", "last", "seen"][..],
        &["where", "did", "you", "see"][..],
        &["when", "did", "you", "see"][..],
        &["when", "was", "the", "last", "time", "you", "saw"][..],
        &["when", "did", "you", "last", "spot"][..],
        &["where", "did", "you", "last", "spot"][..],
        &["have", "you", "seen"][..],
    ] {
        if strip(&w, p).is_some() {
            return tail(p.len());
        }
    }
    // "when was the mug last on the desk", "where was the remote last seen"
    if matches!(w.first().map(String::as_str), Some("where" | "when"))
        && matches!(w.get(1).map(String::as_str), Some("was" | "were" | "is" | "are"))
    {
        let i = w.iter().skip(3).position(|x| x == "last")? + 3;
        let subject = typed_tail(text, 2, i - 2);
        let mut rest_from = i + 1;
        if w.get(rest_from).is_some_and(|x| x == "seen") {
            rest_from += 1;
        }
        let rest = typed_tail(text, rest_from, n.saturating_sub(rest_from));
        let q = if rest.is_empty() { subject } else { format!("{subject} {rest}") };
        return (!q.is_empty()).then_some(q);
    }
    None
}

/// What `text` asks for, given the names of the stored presets.
pub fn parse<'a>(text: &str, presets: impl IntoIterator<Item = &'a str>) -> Result<Parsed, ParseError> {
    let w = words(text);
    let joined = w.join(" ");
    // Save: "save this view as X", "remember this view as X", "save as X", "call this view X".
    for p in [
        &["save", "this", "view", "as"][..],
        &["save", "the", "view", "as"][..],
        &["save", "view", "as"][..],
        &["save", "this", "as"][..],
        &["save", "as"][..],
        &["remember", "this", "view", "as"][..],
        &["remember", "this", "as"][..],
        &["call", "this", "view"][..],
    ] {
        if let Some(rest) = strip(&w, p) {
            if rest.is_empty() {
                return Err(ParseError::NoName);
            }
            return check_preset_name(&typed_tail(text, p.len(), rest.len())).map(Parsed::SavePreset);
        }
    }
    for p in [&["tell", "me", "when"][..], &["let", "me", "know", "when"][..], &["notify", "me", "when"][..]] {
        if let Some(rest) = strip(&w, p) {
            if rest.is_empty() {
                return Err(ParseError::NoCondition);
            }
            return Ok(Parsed::Watch(typed_tail(text, p.len(), rest.len())));
        }
    }
    match joined.as_str() {
        "back"
        | "go back"
        | "look back"
        | "previous"
        | "previous view"
        | "the previous view"
        | "undo"
        | "go back to the previous view" => return Ok(Parsed::Back),
        "again" | "look again" | "once more" | "repeat" | "same again" | "do it again" => return Ok(Parsed::Again),
        _ => {}
    }
    if let Some((d, s)) = relative(&w) {
        return Ok(Parsed::Relative(d, s));
    }
    // A preset: the whole instruction is its name, or a verb of looking plus its name.
    let presets: Vec<&str> = presets.into_iter().collect();
    let target = strip_any(
        &w,
        &[
            &["look", "at", "the"],
            &["look", "at"],
            &["go", "to", "the"],
            &["go", "to"],
            &["show", "me", "the"],
            &["show", "me"],
            &["show", "the"],
            &["show"],
            &["watch", "the"],
            &["watch"],
        ],
    )
    .join(" ");
    for candidate in [joined.as_str(), target.as_str()] {
        if let Some(name) = presets.iter().find(|p| preset_key(p) == candidate) {
            return Ok(Parsed::Preset(name.to_string()));
        }
    }
    Ok(Parsed::Look(text.trim().to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use Direction::*;
    use Parsed::*;
    use Step::*;

    /// The grammar, row by row: instruction → what it means, with presets "door" and
    /// "Desk Lamp" stored.
    #[test]
    fn grammar_table() {
        let presets = ["door", "Desk Lamp"];
        let rel = |d, s| Ok(Relative(d, s));
        let look = |t: &str| Ok(Look(t.to_string()));
        let cases: &[(&str, Result<Parsed, ParseError>)] = &[
            ("left", rel(Left, Normal)),
            ("Left.", rel(Left, Normal)),
            ("more to the left", rel(Left, Normal)),
            ("a little more to the left", rel(Left, Small)),
            ("a lot more to the left", rel(Left, Large)),
            ("A bit more to the right, please", rel(Right, Small)),
            ("more right", rel(Right, Normal)),
            ("right a little", rel(Right, Small)),
            ("up", rel(Up, Normal)),
            ("down", rel(Down, Normal)),
            ("tilt up", rel(Up, Normal)),
            ("look higher", rel(Up, Normal)),
            ("a little lower", rel(Down, Small)),
            ("turn way left", rel(Left, Large)),
            ("please pan slightly right", rel(Right, Small)),
            ("back", Ok(Back)),
            ("Go back!", Ok(Back)),
            ("previous view", Ok(Back)),
            ("again", Ok(Again)),
            ("Tell me when someone is at the desk.", Ok(Watch("someone is at the desk".into()))),
            ("let me know when the door opens", Ok(Watch("the door opens".into()))),
            ("tell me when", Err(ParseError::NoCondition)),
            ("look again", Ok(Again)),
            ("save this view as front door", Ok(SavePreset("front door".into()))),
            ("Save this view as \"Front Door\".", Ok(SavePreset("Front Door".into()))),
            ("remember this view as desk", Ok(SavePreset("desk".into()))),
            ("save as door", Ok(SavePreset("door".into()))),
            ("door", Ok(Preset("door".into()))),
            ("DOOR", Ok(Preset("door".into()))),
            ("look at door", Ok(Preset("door".into()))),
            ("look at the door", Ok(Preset("door".into()))),
            ("go to the desk lamp", Ok(Preset("Desk Lamp".into()))),
            ("show me desk lamp", Ok(Preset("Desk Lamp".into()))),
            // Not the grammar: the VLM's.
            ("find the mug", look("find the mug")),
            ("look at the left speaker", look("look at the left speaker")),
            ("look up at the clock", look("look up at the clock")),
            ("left of the mug", look("left of the mug")),
            ("the door handle", look("the door handle")),
            ("look at the doors", look("look at the doors")),
            ("  where are my headphones?  ", look("where are my headphones?")),
            ("backpack", look("backpack")),
            ("", look("")),
            // What it refuses.
            ("save this view as", Err(ParseError::NoName)),
            ("save as !!!", Err(ParseError::NoName)),
            ("save this view as left", Err(ParseError::BadName("left".into()))),
            ("save as back", Err(ParseError::BadName("back".into()))),
            ("save as a/b", Err(ParseError::BadName("a/b".into()))),
            (
                "save as a view with a name far longer than forty characters",
                Err(ParseError::NameTooLong("a view with a name far longer than forty".into())),
            ),
        ];
        for (text, want) in cases {
            assert_eq!(&parse(text, presets), want, "{text:?}");
        }
    }

    #[test]
    fn memory_questions() {
        let cases: &[(&str, Option<&str>)] = &[
            ("where did you last see my keys?", Some("my keys")),
            ("Where did you last see my Keys", Some("my Keys")),
            ("when did you last see the mug", Some("the mug")),
            ("When was the mug last on the desk?", Some("the mug on the desk")),
            ("where was the remote last seen?", Some("the remote")),
            ("where did you see my headphones last?", Some("my headphones")),
            ("when was the last time you saw the cat", Some("the cat")),
            ("please, have you seen my glasses?", Some("my glasses")),
            ("where were my keys last seen", Some("my keys")),
            // Not memory questions: looks (or nothing to ask about).
            ("where are my headphones?", None),
            ("find the mug", None),
            ("where did you last see", None),
            ("when was the mug on the desk", None),
            ("look at the last mug", None),
        ];
        for (text, want) in cases {
            assert_eq!(memory_question(text).as_deref(), *want, "{text:?}");
        }
    }

    #[test]
    fn steps_are_documented_angles() {
        assert_eq!(Step::Small.degrees(), 5.0);
        assert_eq!(Step::Normal.degrees(), 10.0);
        assert_eq!(Step::Large.degrees(), 20.0);
    }

    /// Any text parses to something (no panic on odd characters or lengths).
    #[test]
    fn any_text_parses() {
        let odd = ["\u{0}", "🙂🙂", "save as 🙂", "save as \u{202e}door", "a\tlittle\nleft", "…", "left left"];
        for t in odd {
            let _ = parse(t, ["door"]);
        }
        let long = "left ".repeat(10_000);
        assert!(matches!(parse(&long, ["door"]), Ok(Look(_))));
        let long_save = format!("save as {}", "x".repeat(10_000));
        assert!(matches!(parse(&long_save, ["door"]), Err(ParseError::NameTooLong(_))));
    }
}
