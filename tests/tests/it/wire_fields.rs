//! ARCHITECTURE.md's invariant "nothing outside `proto` names a wire
//! message's fields", checked on the sources: no file under `actor/src` or
//! `learner/src` may
//!
//! - (a) build or destructure a wire message (`pb::JoinRequest { … }`),
//! - (b) import a wire message type by name (`use dialnav_proto::pb::{Trajectory}`;
//!   importing `pb` itself or its `learner_client` / `learner_server` is fine),
//! - (c) read or write a field that only wire messages have (`.want_more`,
//!   not followed by `(`).
//!
//! The messages and their fields come from `proto/dialnav/v1/dialnav.proto`
//! and `policy.proto`;
//! a field name that a Rust struct of `common`, `learner` or `actor` also
//! declares (`num_envs`, `seed`, …) cannot be told apart without types and is
//! left out of (c). Comments, strings and char literals are blanked before
//! scanning. Plain text scanning, std only: rough, but a wire field read
//! by name fails here with its file and line.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use dialnav_tests::{rust_files, workspace_root};

fn root() -> PathBuf {
    workspace_root()
}

fn is_ident(c: char) -> bool {
    c.is_alphanumeric() || c == '_'
}

/// The source with comments, string literals and char literals replaced by
/// spaces (newlines kept, so line numbers hold).
fn blank(src: &str) -> Vec<char> {
    let s: Vec<char> = src.chars().collect();
    let mut out = s.clone();
    let mut i = 0;
    let wipe = |out: &mut Vec<char>, from: usize, to: usize| {
        for c in &mut out[from..to] {
            if *c != '\n' {
                *c = ' ';
            }
        }
    };
    while i < s.len() {
        let c = s[i];
        let next = s.get(i + 1).copied();
        if c == '/' && next == Some('/') {
            let end = (i..s.len()).find(|&j| s[j] == '\n').unwrap_or(s.len());
            wipe(&mut out, i, end);
            i = end;
        } else if c == '/' && next == Some('*') {
            let (mut j, mut depth) = (i + 2, 1);
            while j < s.len() && depth > 0 {
                if s[j] == '/' && s.get(j + 1) == Some(&'*') {
                    depth += 1;
                    j += 2;
                } else if s[j] == '*' && s.get(j + 1) == Some(&'/') {
                    depth -= 1;
                    j += 2;
                } else {
                    j += 1;
                }
            }
            wipe(&mut out, i, j);
            i = j;
        } else if c == 'r'
            && (i == 0
                || !is_ident(s[i - 1])
                || (s[i - 1] == 'b' && (i < 2 || !is_ident(s[i - 2]))))
            && matches!(next, Some('"' | '#'))
            && {
                let hashes = s[i + 1..].iter().take_while(|&&c| c == '#').count();
                s.get(i + 1 + hashes) == Some(&'"')
            }
        {
            // A raw string: r"…", r#"…"#.
            let hashes = s[i + 1..].iter().take_while(|&&c| c == '#').count();
            let mut j = i + 2 + hashes;
            while j < s.len() {
                if s[j] == '"'
                    && s[j + 1..]
                        .iter()
                        .take(hashes)
                        .filter(|&&c| c == '#')
                        .count()
                        == hashes
                {
                    j += 1 + hashes;
                    break;
                }
                j += 1;
            }
            wipe(&mut out, i, j.min(s.len()));
            i = j;
        } else if c == '"' {
            let mut j = i + 1;
            while j < s.len() && s[j] != '"' {
                j += if s[j] == '\\' { 2 } else { 1 };
            }
            wipe(&mut out, i, (j + 1).min(s.len()));
            i = j + 1;
        } else if c == '\'' {
            // A char literal ('x', '\n', '\u{..}'), not a lifetime ('a).
            if next == Some('\\') {
                let end = (i + 3..s.len()).find(|&j| s[j] == '\'').unwrap_or(s.len());
                wipe(&mut out, i, (end + 1).min(s.len()));
                i = end + 1;
            } else if s.get(i + 2) == Some(&'\'') {
                wipe(&mut out, i, i + 3);
                i += 3;
            } else {
                i += 1;
            }
        } else {
            i += 1;
        }
    }
    out
}

/// The identifier starting at `i`, if any.
fn ident_at(s: &[char], i: usize) -> Option<String> {
    let first = *s.get(i)?;
    if !(first.is_alphabetic() || first == '_') {
        return None;
    }
    let end = (i..s.len()).find(|&j| !is_ident(s[j])).unwrap_or(s.len());
    Some(s[i..end].iter().collect())
}

fn next_non_space(s: &[char], mut i: usize) -> Option<(usize, char)> {
    while i < s.len() {
        if !s[i].is_whitespace() {
            return Some((i, s[i]));
        }
        i += 1;
    }
    None
}

fn line_of(s: &[char], i: usize) -> usize {
    1 + s[..i].iter().filter(|&&c| c == '\n').count()
}

/// The index just past the bracket matching the one at `open`.
fn matching(s: &[char], open: usize) -> usize {
    let mut depth = 0i32;
    for (j, &c) in s.iter().enumerate().skip(open) {
        match c {
            '{' | '(' | '[' => depth += 1,
            '}' | ')' | ']' => {
                depth -= 1;
                if depth == 0 {
                    return j + 1;
                }
            }
            _ => {}
        }
    }
    s.len()
}

/// The wire contract: message names and every field name of any message.
fn wire_contract() -> (BTreeSet<String>, BTreeSet<String>) {
    let text: String = ["dialnav.proto", "policy.proto"]
        .iter()
        .map(|f| std::fs::read_to_string(root().join("proto/dialnav/v1").join(f)).unwrap())
        .collect::<Vec<_>>()
        .join("\n");
    let s = blank(&text);
    let (mut messages, mut fields) = (BTreeSet::new(), BTreeSet::new());
    let mut i = 0;
    while i < s.len() {
        if ident_at(&s, i).as_deref() == Some("message") && (i == 0 || !is_ident(s[i - 1])) {
            let (j, _) = next_non_space(&s, i + "message".len()).unwrap();
            let name = ident_at(&s, j).unwrap();
            let open = (j..s.len()).find(|&k| s[k] == '{').unwrap();
            let close = matching(&s, open);
            let body: String = s[open + 1..close - 1].iter().collect();
            // `[optional|repeated] type name = N;`
            for decl in body.split(';') {
                let Some((lhs, _)) = decl.split_once('=') else {
                    continue;
                };
                if let Some(field) = lhs.split_whitespace().last() {
                    fields.insert(field.to_owned());
                }
            }
            messages.insert(name);
            i = close;
        } else {
            i += 1;
        }
    }
    assert!(messages.contains("JoinRequest") && fields.contains("want_more"));
    assert!(messages.contains("ActRequest") && fields.contains("perception"));
    (messages, fields)
}

/// Field names of the Rust structs (named fields) declared in `files`.
fn struct_fields(files: &[PathBuf]) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    for file in files {
        let s = blank(&std::fs::read_to_string(file).unwrap());
        let mut i = 0;
        while i < s.len() {
            let word = ident_at(&s, i);
            if word.as_deref() != Some("struct") || (i > 0 && is_ident(s[i - 1])) {
                i += word.map_or(1, |w| w.chars().count());
                continue;
            }
            i += "struct".len();
            let Some((j, _)) = next_non_space(&s, i) else {
                break;
            };
            if ident_at(&s, j).is_none() {
                continue;
            }
            // Up to the body: `{` (named fields) unless `;` or `(` first.
            let Some(open) = (j..s.len()).find(|&k| matches!(s[k], '{' | ';' | '(')) else {
                break;
            };
            if s[open] != '{' {
                i = open;
                continue;
            }
            let close = matching(&s, open);
            // Top-level `name:` items of the body.
            let mut depth = 0;
            let mut k = open + 1;
            let mut at_item = true;
            while k < close - 1 {
                match s[k] {
                    '-' if s.get(k + 1) == Some(&'>') => k += 1,
                    '{' | '(' | '[' | '<' => depth += 1,
                    '}' | ')' | ']' | '>' => depth -= 1,
                    ',' if depth == 0 => at_item = true,
                    '#' if depth == 0 => {}
                    c if depth == 0 && at_item && (c.is_alphabetic() || c == '_') => {
                        let w = ident_at(&s, k).unwrap();
                        let n = w.chars().count();
                        if w != "pub"
                            && let Some((m, ':')) = next_non_space(&s, k + n)
                            && s.get(m + 1) != Some(&':')
                        {
                            out.insert(w);
                            at_item = false;
                        }
                        k += n;
                        continue;
                    }
                    _ => {}
                }
                k += 1;
            }
            i = close;
        }
    }
    out
}

#[derive(Debug)]
struct Hit {
    file: String,
    line: usize,
    what: String,
}

fn scan(
    file: &Path,
    messages: &BTreeSet<String>,
    wire_only: &BTreeSet<String>,
    hits: &mut Vec<Hit>,
) {
    let s = blank(&std::fs::read_to_string(file).unwrap());
    let name = file
        .strip_prefix(root())
        .unwrap_or(file)
        .display()
        .to_string();
    let mut hit = |i: usize, what: String| {
        hits.push(Hit {
            file: name.clone(),
            line: line_of(&s, i),
            what,
        })
    };
    let mut i = 0;
    while i < s.len() {
        let before = if i > 0 { s[i - 1] } else { ' ' };
        // (a) `pb::Message {`
        if s[i..].starts_with(&['p', 'b', ':', ':']) && !is_ident(before) {
            // A return type (`-> pb::X {`) is not a literal.
            let returned = s[..i]
                .iter()
                .rev()
                .find(|c| !c.is_whitespace())
                .is_some_and(|&c| c == '>')
                && s[..i].iter().rev().skip_while(|c| c.is_whitespace()).nth(1) == Some(&'-');
            if let Some(m) = ident_at(&s, i + 4)
                && !returned
                && messages.contains(&m)
                && let Some((_, '{')) = next_non_space(&s, i + 4 + m.chars().count())
            {
                hit(i, format!("builds or destructures `pb::{m} {{ … }}`"));
            }
            i += 4;
            continue;
        }
        // (b) `use …pb::…;` naming a message.
        if ident_at(&s, i).as_deref() == Some("use") && !is_ident(before) {
            let end = (i..s.len()).find(|&k| s[k] == ';').unwrap_or(s.len());
            let stmt: String = s[i..end].iter().collect();
            if let Some(at) = stmt.find("pb::") {
                let tail = &stmt[at + 4..];
                let names = tail
                    .split(|c: char| !is_ident(c))
                    .filter(|w| messages.contains(*w));
                for m in names {
                    hit(i, format!("imports the wire message `{m}`"));
                }
            }
            i = end;
            continue;
        }
        // (c) `.field` not followed by `(` (not `..`, not a number).
        if s[i] == '.'
            && before != '.'
            && s.get(i + 1) != Some(&'.')
            && let Some(field) = ident_at(&s, i + 1)
        {
            let after = i + 1 + field.chars().count();
            let call = matches!(next_non_space(&s, after), Some((_, '(')))
                || s[after..].starts_with(&[':', ':']);
            if wire_only.contains(&field) && !call {
                hit(i, format!("names the wire field `.{field}`"));
            }
            i = after;
            continue;
        }
        i += 1;
    }
}

#[test]
fn no_wire_message_field_is_named_outside_proto() {
    let root = root();
    let (messages, fields) = wire_contract();
    let mut domain = Vec::new();
    for krate in ["common", "learner", "actor"] {
        domain.extend(rust_files(&root.join(krate).join("src")));
    }
    let homonyms = struct_fields(&domain);
    let wire_only: BTreeSet<String> = fields.difference(&homonyms).cloned().collect();
    println!(
        "wire messages: {}",
        messages.iter().cloned().collect::<Vec<_>>().join(", ")
    );
    println!(
        "fields scanned (wire only): {}",
        wire_only.iter().cloned().collect::<Vec<_>>().join(", ")
    );
    println!(
        "fields left out (a Rust struct has them too): {}",
        fields
            .intersection(&homonyms)
            .cloned()
            .collect::<Vec<_>>()
            .join(", ")
    );
    // The guard itself must have something to guard.
    for must in [
        "proto_version",
        "want_more",
        "run_complete",
        "collect_seconds",
    ] {
        assert!(wire_only.contains(must), "{must} is no longer scanned");
    }
    let mut hits = Vec::new();
    for krate in ["actor", "learner"] {
        for file in rust_files(&root.join(krate).join("src")) {
            scan(&file, &messages, &wire_only, &mut hits);
        }
    }
    let report: Vec<String> = hits
        .iter()
        .map(|h| format!("{}:{}: {}", h.file, h.line, h.what))
        .collect();
    assert!(
        hits.is_empty(),
        "{} place(s) outside proto name a wire message's fields (call dialnav_proto's conversions instead):\n{}",
        hits.len(),
        report.join("\n")
    );
}

#[test]
fn the_scanner_sees_what_it_must_and_ignores_comments_and_strings() {
    let dir = std::env::temp_dir().join(format!("dialnav-wire-fields-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("sample.rs");
    std::fs::write(
        &file,
        r##"use dialnav_proto::pb::{self, learner_client::LearnerClient};
use dialnav_proto::pb::{WeightsChunk, learner_server::LearnerServer};
// r.want_more in a comment
/* pb::PushReply { } */
fn f(r: pb::PushReply) -> pb::JoinRequest {
    let m = "JoinRequest.proto_version: r.want_more";
    let c = ('"', '\'', b'"');
    let _ = (r#"x.want_more"#, br"\", b"a.want_more");
    let x = r.want_more;
    let y = s.want_more();
    let z = 0..count;
    pb::JoinRequest { run_id: 1, ..Default::default() }
}
"##,
    )
    .unwrap();
    let (messages, _) = wire_contract();
    let wire_only: BTreeSet<String> = ["want_more", "count"].map(String::from).into();
    let mut hits = Vec::new();
    scan(&file, &messages, &wire_only, &mut hits);
    let _ = std::fs::remove_dir_all(&dir);
    let got: Vec<(usize, &str)> = hits.iter().map(|h| (h.line, h.what.as_str())).collect();
    assert_eq!(
        got,
        [
            (2, "imports the wire message `WeightsChunk`"),
            (9, "names the wire field `.want_more`"),
            (12, "builds or destructures `pb::JoinRequest { … }`"),
        ],
        "{hits:#?}"
    );
    let fields = struct_fields(&[file_with(
        &dir,
        "pub struct A { pub x: u64, #[serde(default)] y: Vec<(u8, u16)>, pub(crate) z: u8 }\nstruct T(u8);\nstruct U;",
    )]);
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(fields, ["x", "y", "z"].map(String::from).into());
}

fn file_with(dir: &Path, text: &str) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let file = dir.join("structs.rs");
    std::fs::write(&file, text).unwrap();
    file
}
