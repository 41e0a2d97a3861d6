//! OpenAI CLIP's tokenizer: byte-level BPE over a 49408-token vocabulary, lower-cased,
//! whitespace collapsed, `<|startoftext|>` ... `<|endoftext|>`, at most 77 tokens.
//!
//! The BPE, the normalization (NFC, whitespace, lower-case) and the pre-tokenizing regex
//! come from a Hugging Face `tokenizer.json` run by the `tokenizers` crate. OpenAI's
//! tokenizer also runs `ftfy.fix_text` and `html.unescape` twice before that; Hugging
//! Face's fast tokenizer does not, and so differs on curly quotes, HTML entities, ligatures
//! and full-width letters. [`openai_clean`] does the parts of that clean-up that matter for
//! typed instructions, so that the ids are OpenAI's there too. Not reproduced: ftfy's
//! mojibake repair (text decoded with the wrong code page) and the rarer HTML5 entities.

use std::borrow::Cow;
use std::io::Read;
use std::path::Path;

use tokenizers::{Tokenizer, TruncationDirection, TruncationParams, TruncationStrategy};
use unicode_normalization::UnicodeNormalization;

use super::ClipError;

/// OpenAI's vocabulary as a `tokenizer.json`, gzipped (made by `scripts/make-clip-fixture.py`).
static COMMITTED: &[u8] = include_bytes!("../../../models/clip-tokenizer/tokenizer.json.gz");

/// CLIP's tokenizer. Cheap to share: it is `Send + Sync`.
#[derive(Clone)]
pub struct ClipTokenizer {
    inner: Tokenizer,
    context: usize,
    sot: u32,
    eot: u32,
}

impl std::fmt::Debug for ClipTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClipTokenizer").field("vocab", &self.vocab_size()).field("context", &self.context).finish()
    }
}

impl ClipTokenizer {
    /// The tokenizer committed with gaze (OpenAI's `bpe_simple_vocab_16e6`), context 77.
    pub fn committed() -> Result<Self, ClipError> {
        let mut json = Vec::new();
        flate2::read::GzDecoder::new(COMMITTED)
            .read_to_end(&mut json)
            .map_err(|e| ClipError::Tokenizer(format!("the committed tokenizer.json.gz is damaged: {e}")))?;
        Self::from_json_bytes(&json, 77)
    }

    /// A `tokenizer.json` (e.g. the one in a model directory from the hub).
    pub fn from_file(path: &Path, context: usize) -> Result<Self, ClipError> {
        let json = std::fs::read(path).map_err(|e| ClipError::Io { path: path.to_path_buf(), source: e })?;
        Self::from_json_bytes(&json, context).map_err(|e| {
            ClipError::Tokenizer(format!("{}: {}", path.display(), e.to_string().trim_start_matches("tokenizer: ")))
        })
    }

    fn from_json_bytes(json: &[u8], context: usize) -> Result<Self, ClipError> {
        let mut inner =
            Tokenizer::from_bytes(json).map_err(|e| ClipError::Tokenizer(format!("not a tokenizer.json: {e}")))?;
        let id = |t: &str| {
            inner.token_to_id(t).ok_or_else(|| ClipError::Tokenizer(format!("the vocabulary lacks CLIP's {t} token")))
        };
        let (sot, eot) = (id("<|startoftext|>")?, id("<|endoftext|>")?);
        if context < 2 {
            return Err(ClipError::Tokenizer(format!(
                "context length {context} leaves no room for the start and end tokens"
            )));
        }
        inner
            .with_truncation(Some(TruncationParams {
                max_length: context,
                strategy: TruncationStrategy::LongestFirst,
                stride: 0,
                direction: TruncationDirection::Right,
            }))
            .map_err(|e| ClipError::Tokenizer(e.to_string()))?;
        inner.with_padding(None);
        Ok(ClipTokenizer { inner, context, sot, eot })
    }

    /// Token ids of `text`: `<|startoftext|>`, the text's tokens, `<|endoftext|>`; a text of
    /// more than `context - 2` tokens is cut and still ends with `<|endoftext|>`, as OpenAI's
    /// `tokenize(truncate=True)`. No padding.
    pub fn encode(&self, text: &str) -> Result<Vec<i64>, ClipError> {
        let clean = openai_clean(text);
        let enc = self
            .inner
            .encode(clean.as_ref(), true)
            .map_err(|e| ClipError::Tokenizer(format!("cannot tokenize {text:?}: {e}")))?;
        let mut ids: Vec<i64> = enc.get_ids().iter().map(|&i| i64::from(i)).collect();
        // The post-processor is what adds the start and end tokens; a tokenizer.json
        // without one would silently give ids the model was not trained on.
        if ids.first() != Some(&i64::from(self.sot)) || ids.last() != Some(&i64::from(self.eot)) {
            if ids.first() != Some(&i64::from(self.sot)) {
                ids.insert(0, i64::from(self.sot));
            }
            if ids.last() != Some(&i64::from(self.eot)) {
                ids.push(i64::from(self.eot));
            }
            if ids.len() > self.context {
                ids.truncate(self.context);
                ids[self.context - 1] = i64::from(self.eot);
            }
        }
        Ok(ids)
    }

    /// The id of `<|endoftext|>`.
    pub fn eot(&self) -> i64 {
        i64::from(self.eot)
    }

    /// The id of `<|startoftext|>`.
    pub fn sot(&self) -> i64 {
        i64::from(self.sot)
    }

    /// Number of tokens, special ones included.
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// Longest token sequence `encode` returns.
    pub fn context(&self) -> usize {
        self.context
    }
}

/// The clean-up OpenAI's tokenizer does before BPE that Hugging Face's fast tokenizer does
/// not: a subset of `ftfy.fix_text` (HTML entities when the text has no `<`, C1 controls
/// read as Windows-1252, Latin ligatures, full-/half-width forms, curly quotes, control
/// characters), then `html.unescape` twice. Whitespace, NFC and lower-casing are left to
/// the tokenizer's normalizer, which does them as OpenAI's does.
pub fn openai_clean(text: &str) -> Cow<'_, str> {
    let needs = text.chars().any(|c| {
        c == '&'
            || (c as u32) < 0x20
            || ('\u{7f}'..='\u{9f}').contains(&c)
            || LIGATURES.iter().any(|(l, _)| *l == c)
            || ('\u{ff01}'..='\u{ffef}').contains(&c)
            || c == '\u{3000}'
            || c == '\u{2bc}'
            || ('\u{2018}'..='\u{201f}').contains(&c)
            || ('\u{206a}'..='\u{206f}').contains(&c)
            || c == '\u{feff}'
            || ('\u{fff9}'..='\u{fffc}').contains(&c)
    });
    if !needs {
        return Cow::Borrowed(text);
    }
    let mut s = if text.contains('<') { text.to_string() } else { unescape_html(text, true) };
    let mut fixed = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '\u{80}'..='\u{9f}' => fixed.push(cp1252(c as u32).unwrap_or(c)),
            '\u{3000}' => fixed.push(' '),
            '\u{ff01}'..='\u{ffef}' => fixed.extend(c.nfkc()),
            '\u{2bc}' | '\u{2018}'..='\u{201b}' => fixed.push('\''),
            '\u{201c}'..='\u{201f}' => fixed.push('"'),
            '\u{0}'..='\u{8}' | '\u{b}' | '\u{e}'..='\u{1f}' | '\u{7f}' => {}
            '\u{206a}'..='\u{206f}' | '\u{feff}' | '\u{fff9}'..='\u{fffc}' => {}
            _ => match LIGATURES.iter().find(|(l, _)| *l == c) {
                Some((_, r)) => fixed.push_str(r),
                None => fixed.push(c),
            },
        }
    }
    s = unescape_html(&fixed, false);
    Cow::Owned(unescape_html(&s, false))
}

/// ftfy's table of Latin ligatures and digraphs it takes apart.
const LIGATURES: [(char, &str); 23] = [
    ('Ĳ', "IJ"),
    ('ĳ', "ij"),
    ('ŉ', "ʼn"),
    ('Ǳ', "DZ"),
    ('ǲ', "Dz"),
    ('ǳ', "dz"),
    ('Ǆ', "DŽ"),
    ('ǅ', "Dž"),
    ('ǆ', "dž"),
    ('Ǉ', "LJ"),
    ('ǈ', "Lj"),
    ('ǉ', "lj"),
    ('Ǌ', "NJ"),
    ('ǋ', "Nj"),
    ('ǌ', "nj"),
    ('ﬀ', "ff"),
    ('ﬁ', "fi"),
    ('ﬂ', "fl"),
    ('ﬃ', "ffi"),
    ('ﬄ', "ffl"),
    ('ﬅ', "ſt"),
    ('ﬆ', "st"),
    ('\u{fb06}', "st"),
];

/// Windows-1252's characters for 0x80..0x9f (what Python's `html.unescape` and ftfy's
/// `fix_c1_controls` map those code points to).
fn cp1252(c: u32) -> Option<char> {
    const T: [u32; 32] = [
        0x20ac, 0x81, 0x201a, 0x192, 0x201e, 0x2026, 0x2020, 0x2021, 0x2c6, 0x2030, 0x160, 0x2039, 0x152, 0x8d, 0x17d,
        0x8f, 0x90, 0x2018, 0x2019, 0x201c, 0x201d, 0x2022, 0x2013, 0x2014, 0x2dc, 0x2122, 0x161, 0x203a, 0x153, 0x9d,
        0x17e, 0x178,
    ];
    (0x80..=0x9f).contains(&c).then(|| char::from_u32(T[(c - 0x80) as usize])).flatten()
}

/// Named entities decoded (Python's `html.unescape` knows all of HTML5's; these are the
/// ones met in typed text). The first nine are also decoded without a `;`, as Python does.
const ENTITIES: [(&str, &str); 28] = [
    ("amp", "&"),
    ("lt", "<"),
    ("gt", ">"),
    ("quot", "\""),
    ("nbsp", "\u{a0}"),
    ("copy", "©"),
    ("reg", "®"),
    ("deg", "°"),
    ("eacute", "é"),
    ("apos", "'"),
    ("hellip", "…"),
    ("mdash", "—"),
    ("ndash", "–"),
    ("lsquo", "‘"),
    ("rsquo", "’"),
    ("ldquo", "“"),
    ("rdquo", "”"),
    ("laquo", "«"),
    ("raquo", "»"),
    ("trade", "™"),
    ("euro", "€"),
    ("pound", "£"),
    ("times", "×"),
    ("middot", "·"),
    ("bull", "•"),
    ("egrave", "è"),
    ("agrave", "à"),
    ("ccedil", "ç"),
];

/// Decodes character references `&#N;`, `&#xH;` and the entities above. `strict` (ftfy's
/// own pass) needs the `;`; Python's `html.unescape` does not.
fn unescape_html(s: &str, strict: bool) -> String {
    if !s.contains('&') {
        return s.to_string();
    }
    let mut out = String::with_capacity(s.len());
    let mut rest = s;
    while let Some(i) = rest.find('&') {
        out.push_str(&rest[..i]);
        rest = &rest[i..];
        match decode_reference(&rest[1..], strict) {
            Some((text, used)) => {
                out.push_str(&text);
                rest = &rest[1 + used..];
            }
            None => {
                out.push('&');
                rest = &rest[1..];
            }
        }
    }
    out.push_str(rest);
    out
}

/// Decodes the reference at the start of `s` (just after `&`): the text and the bytes used.
fn decode_reference(s: &str, strict: bool) -> Option<(String, usize)> {
    if let Some(num) = s.strip_prefix('#') {
        let (hex, digits) = match num.strip_prefix(['x', 'X']) {
            Some(h) => (true, h),
            None => (false, num),
        };
        let n = digits.chars().take_while(|c| if hex { c.is_ascii_hexdigit() } else { c.is_ascii_digit() }).count();
        if n == 0 {
            return None;
        }
        let semi = digits[n..].starts_with(';');
        if strict && !semi {
            return None;
        }
        let used = 1 + usize::from(hex) + n + usize::from(semi);
        let value = u32::from_str_radix(&digits[..n], if hex { 16 } else { 10 }).unwrap_or(u32::MAX);
        let c = match value {
            0x80..=0x9f => cp1252(value).unwrap_or('\u{fffd}'),
            0 | 0xd800..=0xdfff => '\u{fffd}',
            v => char::from_u32(v).unwrap_or('\u{fffd}'),
        };
        return Some((c.to_string(), used));
    }
    for (k, (name, text)) in ENTITIES.iter().enumerate() {
        if let Some(after) = s.strip_prefix(name) {
            if after.starts_with(';') {
                return Some((text.to_string(), name.len() + 1));
            }
            if !strict && k < 9 {
                return Some((text.to_string(), name.len()));
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clean_up_matches_ftfy_and_html_unescape_on_typical_cases() {
        assert_eq!(openai_clean("find the mug"), "find the mug");
        assert_eq!(openai_clean("It’s “quoted”"), "It's \"quoted\"");
        assert_eq!(openai_clean("Tom &amp; Jerry &lt;3 &#39;hi&#39; &#x263A;"), "Tom & Jerry <3 'hi' ☺");
        assert_eq!(openai_clean("&amp;lt;"), "<");
        assert_eq!(openai_clean("ﬁnd the ｃｕｐ　ＮＯＷ"), "find the cup NOW");
        assert_eq!(openai_clean("a\u{7}b\u{feff}c"), "abc");
        assert_eq!(openai_clean("AT&T & co"), "AT&T & co");
        assert_eq!(openai_clean("&#128;"), "€");
    }

    #[test]
    fn committed_tokenizer_loads_with_clip_special_tokens() {
        let t = ClipTokenizer::committed().unwrap();
        assert_eq!((t.sot(), t.eot(), t.vocab_size(), t.context()), (49406, 49407, 49408, 77));
        assert_eq!(t.encode("").unwrap(), vec![49406, 49407]);
        let long = t.encode(&"word ".repeat(200)).unwrap();
        assert_eq!(long.len(), 77);
        assert_eq!(long[76], 49407);
    }
}
