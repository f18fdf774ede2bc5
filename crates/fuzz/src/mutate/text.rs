//! Mutations of text formats (`calib.txt`, pose text, TOML, intrinsics, and JSON when it no
//! longer parses): numbers replaced by NaN / inf / −1 / 1e30 / 0 / huge integers, tokens and
//! lines deleted, duplicated or swapped, keys changed, and stray syntax inserted.

use crate::choices::Choices;

/// What a number may become.
const NUMBERS: &[&str] = &[
    "NaN",
    "nan",
    "inf",
    "-inf",
    "+inf",
    "infinity",
    "-1",
    "-0",
    "0",
    "1",
    "1e30",
    "-1e30",
    "1e308",
    "1e309",
    "-1e309",
    "1e-320",
    "18446744073709551616",
    "18446744073709551615",
    "9223372036854775807",
    "9223372036854775808",
    "-9223372036854775809",
    "4294967296",
    "4294967295",
    "2147483648",
    "65536",
    "1000000000",
    "123456789012345678901234567890",
    "0.5",
    "1.",
    "",
    ".",
    "e5",
    "1e",
    "--1",
    "0x1f",
    "1_000",
    "3.4028236e38",
];

/// Stray syntax of the formats read here.
const SNIPPETS: &[&str] = &[
    "\n",
    ":",
    "=",
    "[",
    "]",
    "[[",
    "]]",
    "{",
    "}",
    "\"",
    "'",
    "\\",
    "\0",
    ",",
    "#",
    " ",
    "\t",
    "\r\n",
    "é",
    "\u{feff}",
    "\u{1F980}",
    "True",
    "nan",
    "-",
    "e",
    ".",
    "\"\"\"",
    "[a]\n",
    "a.b=1\n",
    ": ",
    "P2:",
    "Tr:",
];

/// A byte range of the text.
type Span = (usize, usize);

fn is_number_byte(b: u8) -> bool {
    b.is_ascii_digit() || matches!(b, b'.' | b'-' | b'+' | b'e' | b'E')
}

fn is_ident_byte(b: u8) -> bool {
    b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.')
}

/// Runs of number characters holding a digit and not glued to an identifier before them.
fn numbers(text: &[u8]) -> Vec<Span> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < text.len() {
        if is_number_byte(text[i]) && (i == 0 || !text[i - 1].is_ascii_alphabetic()) {
            let start = i;
            while i < text.len() && is_number_byte(text[i]) {
                i += 1;
            }
            if text[start..i].iter().any(u8::is_ascii_digit) {
                out.push((start, i));
            }
        } else {
            i += 1;
        }
    }
    out
}

/// Whitespace-separated tokens.
fn tokens(text: &[u8]) -> Vec<Span> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < text.len() {
        if text[i].is_ascii_whitespace() {
            i += 1;
            continue;
        }
        let start = i;
        while i < text.len() && !text[i].is_ascii_whitespace() {
            i += 1;
        }
        out.push((start, i));
    }
    out
}

/// Lines, each with its newline.
fn lines(text: &[u8]) -> Vec<Span> {
    let mut out = Vec::new();
    let mut start = 0;
    for (i, &b) in text.iter().enumerate() {
        if b == b'\n' {
            out.push((start, i + 1));
            start = i + 1;
        }
    }
    if start < text.len() {
        out.push((start, text.len()));
    }
    out
}

/// Keys: `KEY:` and `key =` at the start of a line, and `"key":` anywhere.
fn keys(text: &[u8]) -> Vec<Span> {
    let mut out = Vec::new();
    for (start, end) in lines(text) {
        let line = &text[start..end];
        let lead = line.iter().take_while(|b| b.is_ascii_whitespace()).count();
        let ident = line[lead..].iter().take_while(|&&b| is_ident_byte(b)).count();
        if ident > 0 {
            let after = line[lead + ident..].iter().find(|b| !b.is_ascii_whitespace());
            if matches!(after, Some(b':' | b'=')) {
                out.push((start + lead, start + lead + ident));
            }
        }
    }
    let mut i = 0;
    while i < text.len() {
        if text[i] == b'"' {
            let start = i + 1;
            let mut j = start;
            while j < text.len() && text[j] != b'"' && text[j] != b'\n' {
                j += 1;
            }
            let colon = text[(j + 1).min(text.len())..].iter().find(|b| !b.is_ascii_whitespace());
            if j < text.len() && text[j] == b'"' && colon == Some(&b':') {
                out.push((start, j));
            }
            i = j + 1;
        } else {
            i += 1;
        }
    }
    out
}

fn replace(text: &mut Vec<u8>, (start, end): Span, with: &[u8]) {
    text.splice(start..end, with.iter().copied());
}

/// A number as text: one of [`NUMBERS`], or a random integer or float.
pub fn number(c: &mut Choices) -> String {
    match c.below(8) {
        0 => (c.u64() >> c.below(64)).to_string(),
        1 => format!("-{}", c.u64() >> c.below(64)),
        2 => format!("{:e}", f64::from_bits(c.u64())),
        _ => c.pick(NUMBERS).to_string(),
    }
}

/// One text-aware mutation of `text`.
pub fn mutate(c: &mut Choices, text: &mut Vec<u8>) {
    match c.below(12) {
        0..=3 => {
            let spans = numbers(text);
            if !spans.is_empty() {
                let span = *c.pick(&spans);
                let with = number(c);
                replace(text, span, with.as_bytes());
                return;
            }
        }
        4 => {
            let spans = tokens(text);
            if !spans.is_empty() {
                let (s, e) = *c.pick(&spans);
                match c.below(3) {
                    0 => replace(text, (s, e), b""),
                    1 => {
                        let token = text[s..e].to_vec();
                        text.splice(e..e, std::iter::once(b' ').chain(token));
                    }
                    _ => {
                        let (s2, e2) = *c.pick(&spans);
                        let other = text[s2..e2].to_vec();
                        replace(text, (s, e), &other);
                    }
                }
                return;
            }
        }
        5 | 6 => {
            let spans = lines(text);
            if !spans.is_empty() {
                let (s, e) = *c.pick(&spans);
                match c.below(5) {
                    0 | 1 => replace(text, (s, e), b""),
                    2 => {
                        let line = text[s..e].to_vec();
                        text.splice(e..e, line);
                    }
                    3 => {
                        let (s2, e2) = *c.pick(&spans);
                        let (a, b) = (text[s..e].to_vec(), text[s2..e2].to_vec());
                        if s2 > s {
                            replace(text, (s2, e2), &a);
                            replace(text, (s, e), &b);
                        } else if s2 < s {
                            replace(text, (s, e), &b);
                            replace(text, (s2, e2), &a);
                        }
                    }
                    _ => {
                        let cut = s + c.below(e - s);
                        replace(text, (cut, e), b"\n");
                    }
                }
                return;
            }
        }
        7 | 8 => {
            let spans = keys(text);
            if !spans.is_empty() {
                let (s, e) = *c.pick(&spans);
                let key = text[s..e].to_vec();
                let with: Vec<u8> = match c.below(5) {
                    0 => {
                        let (s2, e2) = *c.pick(&spans);
                        text[s2..e2].to_vec()
                    }
                    1 if !key.is_empty() => {
                        let mut k = key.clone();
                        k.remove(c.below(k.len()));
                        k
                    }
                    2 => [key.as_slice(), b"x"].concat(),
                    3 => key.to_ascii_lowercase(),
                    _ => key.to_ascii_uppercase(),
                };
                replace(text, (s, e), &with);
                return;
            }
        }
        9 => {
            let at = c.position(text.len() + 1).min(text.len());
            let snippet = c.pick(SNIPPETS).as_bytes().to_vec();
            text.splice(at..at, snippet);
            return;
        }
        10 => {
            // a long run (a line of digits, deep nesting) where one token was
            let at = c.position(text.len() + 1).min(text.len());
            const UNITS: [&[u8]; 5] = [b"9", b"[", b"{\"a\":", b" ", b"0,"];
            let unit = UNITS[c.below(UNITS.len())];
            let n = c.range(64, 4096);
            text.splice(at..at, unit.iter().copied().cycle().take(n * unit.len()));
            return;
        }
        _ => {}
    }
    super::bytes::mutate(c, text, None);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_numbers_keys_and_lines() {
        let text = b"P2: 7.07e+02 -1 x3\nkind = \"tiny\"\n{\"token\": 5}";
        let found: Vec<&[u8]> = numbers(text).iter().map(|&(s, e)| &text[s..e]).collect();
        assert_eq!(found, vec![b"7.07e+02".as_slice(), b"-1", b"5"]);
        let found: Vec<&[u8]> = keys(text).iter().map(|&(s, e)| &text[s..e]).collect();
        assert_eq!(found, vec![b"P2".as_slice(), b"kind", b"token"]);
        assert_eq!(lines(text).len(), 3);
    }
}
