//! Positions of things in a RON graph file, so semantic problems point at `line:col` even
//! though serde hands us plain values.

use std::fmt;

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Default)]
pub struct Position {
    pub line: usize,
    pub col: usize,
}

impl fmt::Display for Position {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}", self.line, self.col)
    }
}

fn is_ident(c: char) -> bool {
    c.is_alphanumeric() || c == '_'
}

#[derive(Clone, Debug, PartialEq)]
enum Tok {
    Str(String),
    Ident(String),
    Punct(char),
    Other,
}

/// Tokens of a RON file with their positions; comments dropped.
#[derive(Clone, Debug, Default)]
pub struct SourceMap {
    toks: Vec<(Tok, Position)>,
}

impl SourceMap {
    pub fn new(text: &str) -> SourceMap {
        let chars: Vec<char> = text.chars().collect();
        let mut toks = Vec::new();
        let (mut i, mut line, mut col) = (0usize, 1usize, 1usize);
        // Advances over one char, tracking line and column; at the end of the text, stays.
        let step = |i: &mut usize, line: &mut usize, col: &mut usize| {
            let Some(&c) = chars.get(*i) else { return };
            if c == '\n' {
                *line += 1;
                *col = 1;
            } else {
                *col += 1;
            }
            *i += 1;
        };
        while i < chars.len() {
            let c = chars[i];
            let pos = Position { line, col };
            if c.is_whitespace() {
                step(&mut i, &mut line, &mut col);
            } else if c == '/' && chars.get(i + 1) == Some(&'/') {
                while i < chars.len() && chars[i] != '\n' {
                    step(&mut i, &mut line, &mut col);
                }
            } else if c == '/' && chars.get(i + 1) == Some(&'*') {
                // RON block comments nest.
                let mut depth = 0usize;
                while i < chars.len() {
                    if chars[i] == '/' && chars.get(i + 1) == Some(&'*') {
                        depth += 1;
                        step(&mut i, &mut line, &mut col);
                    } else if chars[i] == '*' && chars.get(i + 1) == Some(&'/') {
                        depth -= 1;
                        step(&mut i, &mut line, &mut col);
                        if depth == 0 {
                            step(&mut i, &mut line, &mut col);
                            break;
                        }
                    }
                    step(&mut i, &mut line, &mut col);
                }
            } else if c == '"' {
                let mut s = String::new();
                step(&mut i, &mut line, &mut col);
                while i < chars.len() && chars[i] != '"' {
                    if chars[i] == '\\' && i + 1 < chars.len() {
                        step(&mut i, &mut line, &mut col);
                        // The escapes RON strings share with Rust, so names match serde's.
                        let escaped = match chars[i] {
                            'n' => Some('\n'),
                            'r' => Some('\r'),
                            't' => Some('\t'),
                            '0' => Some('\0'),
                            'x' | 'u' => None,
                            other => Some(other),
                        };
                        if let Some(e) = escaped {
                            s.push(e);
                            step(&mut i, &mut line, &mut col);
                            continue;
                        }
                        let hex: String = if chars[i] == 'x' {
                            chars[i + 1..].iter().take(2).collect()
                        } else {
                            chars[i + 1..]
                                .iter()
                                .skip(1)
                                .take_while(|c| **c != '}')
                                .collect()
                        };
                        let len = if chars[i] == 'x' {
                            hex.chars().count()
                        } else {
                            hex.chars().count() + 2
                        };
                        if let Some(c) = u32::from_str_radix(&hex, 16).ok().and_then(char::from_u32)
                        {
                            s.push(c);
                        }
                        for _ in 0..=len {
                            step(&mut i, &mut line, &mut col);
                        }
                        continue;
                    }
                    s.push(chars[i]);
                    step(&mut i, &mut line, &mut col);
                }
                if i < chars.len() {
                    step(&mut i, &mut line, &mut col);
                }
                toks.push((Tok::Str(s), pos));
            } else if c == 'r'
                && chars.get(i + 1) == Some(&'#')
                && chars.get(i + 2).is_some_and(|c| is_ident(*c))
            {
                // Raw identifier r#name: the name.
                step(&mut i, &mut line, &mut col);
                step(&mut i, &mut line, &mut col);
                let mut s = String::new();
                while i < chars.len() && is_ident(chars[i]) {
                    s.push(chars[i]);
                    step(&mut i, &mut line, &mut col);
                }
                toks.push((Tok::Ident(s), pos));
            } else if c == 'r' && matches!(chars.get(i + 1), Some('#') | Some('"')) {
                // Raw string r#"..."#.
                let mut hashes = 0;
                step(&mut i, &mut line, &mut col);
                while i < chars.len() && chars[i] == '#' {
                    hashes += 1;
                    step(&mut i, &mut line, &mut col);
                }
                step(&mut i, &mut line, &mut col);
                let mut s = String::new();
                while i < chars.len() {
                    if chars[i] == '"' && (1..=hashes).all(|k| chars.get(i + k) == Some(&'#')) {
                        for _ in 0..=hashes {
                            step(&mut i, &mut line, &mut col);
                        }
                        break;
                    }
                    s.push(chars[i]);
                    step(&mut i, &mut line, &mut col);
                }
                toks.push((Tok::Str(s), pos));
            } else if c.is_alphabetic() || c == '_' {
                let mut s = String::new();
                while i < chars.len() && is_ident(chars[i]) {
                    s.push(chars[i]);
                    step(&mut i, &mut line, &mut col);
                }
                toks.push((Tok::Ident(s), pos));
            } else if "()[]{}:,".contains(c) {
                toks.push((Tok::Punct(c), pos));
                step(&mut i, &mut line, &mut col);
            } else {
                while i < chars.len()
                    && !chars[i].is_whitespace()
                    && !"()[]{}:,\"".contains(chars[i])
                {
                    step(&mut i, &mut line, &mut col);
                }
                toks.push((Tok::Other, pos));
            }
        }
        SourceMap { toks }
    }

    /// Index just inside the bracket that opens the value of top-level field `field`.
    fn section(&self, field: &str) -> Option<usize> {
        let mut depth = 0i32;
        for (k, (t, _)) in self.toks.iter().enumerate() {
            match t {
                Tok::Punct('(' | '[' | '{') => depth += 1,
                Tok::Punct(')' | ']' | '}') => depth -= 1,
                Tok::Ident(name)
                    if depth == 1
                        && name == field
                        && self.toks.get(k + 1).map(|t| &t.0) == Some(&Tok::Punct(':')) =>
                {
                    return Some(k + 3);
                }
                _ => {}
            }
        }
        None
    }

    /// Position of a top-level field's name, e.g. `version`.
    pub fn field(&self, field: &str) -> Option<Position> {
        self.section(field).map(|k| self.toks[k - 3].1)
    }

    /// Position of `field:` directly inside top-level field `section`'s value, e.g.
    /// `compute_queues` in `placement: (compute_queues: 9)`; else of `section` itself.
    pub fn section_field(&self, section: &str, field: &str) -> Option<Position> {
        let mut k = self.section(section)?;
        // `placement: PlacementSpec(...)`: the bracket comes after the struct's name.
        if self.toks.get(k).map(|t| &t.0) == Some(&Tok::Punct('(')) {
            k += 1;
        }
        let mut depth = 0i32;
        while let Some((t, pos)) = self.toks.get(k) {
            match t {
                Tok::Punct('(' | '[' | '{') => depth += 1,
                Tok::Punct(')' | ']' | '}') if depth == 0 => break,
                Tok::Punct(')' | ']' | '}') => depth -= 1,
                Tok::Ident(name)
                    if depth == 0
                        && name == field
                        && self.toks.get(k + 1).map(|t| &t.0) == Some(&Tok::Punct(':')) =>
                {
                    return Some(*pos);
                }
                _ => {}
            }
            k += 1;
        }
        self.field(section)
    }

    /// Position of `field:` inside element `index` of the top-level list `section` (first
    /// match, any depth), e.g. `sad_mm` in `views: [ConeBeam(..), ConeBeam(sad_mm: -1)]`; else
    /// of the element; else of `section` itself.
    pub fn list_item_field(&self, section: &str, index: usize, field: &str) -> Option<Position> {
        let start = self.section(section)?;
        // Token ranges of the elements, split at depth-0 commas.
        let mut items = Vec::new();
        let mut from = start;
        let mut depth = 0i32;
        let mut k = start;
        while let Some((t, _)) = self.toks.get(k) {
            match t {
                Tok::Punct('(' | '[' | '{') => depth += 1,
                Tok::Punct(')' | ']' | '}') if depth == 0 => break,
                Tok::Punct(')' | ']' | '}') => depth -= 1,
                Tok::Punct(',') if depth == 0 => {
                    items.push(from..k);
                    from = k + 1;
                }
                _ => {}
            }
            k += 1;
        }
        if from < k {
            items.push(from..k);
        }
        let Some(item) = items.get(index) else {
            return self.field(section);
        };
        item.clone()
            .find(|&k| {
                self.toks[k].0 == Tok::Ident(field.to_string())
                    && self.toks.get(k + 1).map(|t| &t.0) == Some(&Tok::Punct(':'))
            })
            .or(Some(item.start))
            .map(|k| self.toks[k].1)
    }

    /// Keys of the `nodes: { "name": ... }` map, with positions, in file order.
    fn node_keys(&self) -> Vec<(usize, String, Position)> {
        let Some(start) = self.section("nodes") else {
            return Vec::new();
        };
        let mut out = Vec::new();
        let mut depth = 0i32;
        for k in start..self.toks.len() {
            match &self.toks[k].0 {
                Tok::Punct('(' | '[' | '{') => depth += 1,
                Tok::Punct(')' | ']' | '}') => {
                    if depth == 0 {
                        break;
                    }
                    depth -= 1
                }
                Tok::Str(s)
                    if depth == 0
                        && self.toks.get(k + 1).map(|t| &t.0) == Some(&Tok::Punct(':')) =>
                {
                    out.push((k, s.clone(), self.toks[k].1));
                }
                _ => {}
            }
        }
        out
    }

    /// Position of node `name`'s key in the nodes map.
    pub fn node(&self, name: &str) -> Option<Position> {
        self.node_keys()
            .into_iter()
            .find(|(_, n, _)| n == name)
            .map(|(_, _, p)| p)
    }

    /// Position of `field:` inside the declaration of node `name` (first match, any depth).
    pub fn node_field(&self, name: &str, field: &str) -> Option<Position> {
        let keys = self.node_keys();
        let i = keys.iter().position(|(_, n, _)| n == name)?;
        let from = keys[i].0;
        let to = keys.get(i + 1).map_or(self.toks.len(), |k| k.0);
        (from..to)
            .find(|&k| {
                self.toks[k].0 == Tok::Ident(field.to_string())
                    && self.toks.get(k + 1).map(|t| &t.0) == Some(&Tok::Punct(':'))
            })
            .map(|k| self.toks[k].1)
            .or(Some(keys[i].2))
    }

    /// Positions of the two endpoint strings of edge `index`.
    pub fn edge(&self, index: usize) -> Option<(Position, Position)> {
        let start = self.section("edges")?;
        let mut strs = Vec::new();
        let mut depth = 0i32;
        for k in start..self.toks.len() {
            match &self.toks[k].0 {
                Tok::Punct('(' | '[' | '{') => depth += 1,
                Tok::Punct(')' | ']' | '}') => {
                    if depth == 0 {
                        break;
                    }
                    depth -= 1
                }
                Tok::Str(_) => strs.push(self.toks[k].1),
                _ => {}
            }
        }
        Some((*strs.get(2 * index)?, *strs.get(2 * index + 1)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TEXT: &str = r#"// comment "not a string"
(
    version: 1,
    nodes: {
        "a": Thing(x: 1, inner: (y: 2)),
        /* "fake": nested /* deeper */ */
        "b": Other(y: 3),
    },
    edges: [("a.out", "b.in"), ("b", "c")],
)"#;

    #[test]
    fn finds_nodes_fields_and_edges() {
        let m = SourceMap::new(TEXT);
        assert_eq!(m.field("version"), Some(Position { line: 3, col: 5 }));
        assert_eq!(m.node("a"), Some(Position { line: 5, col: 9 }));
        assert_eq!(m.node("b"), Some(Position { line: 7, col: 9 }));
        assert_eq!(m.node("fake"), None);
        assert_eq!(m.node_field("a", "y"), Some(Position { line: 5, col: 34 }));
        assert_eq!(m.node_field("b", "y"), Some(Position { line: 7, col: 20 }));
        assert_eq!(
            m.edge(0),
            Some((Position { line: 9, col: 14 }, Position { line: 9, col: 23 }))
        );
        assert_eq!(m.edge(1).unwrap().1, Position { line: 9, col: 38 });
        assert_eq!(m.edge(2), None);
    }

    #[test]
    fn finds_a_field_of_a_section() {
        let text = "(version: 1,\n placement: (devices: [Kind(Gpu)], compute_queues: 9),\n)";
        let m = SourceMap::new(text);
        let at = |line, col| Some(Position { line, col });
        assert_eq!(m.section_field("placement", "compute_queues"), at(2, 36));
        assert_eq!(m.section_field("placement", "other"), at(2, 2));
        let named = SourceMap::new("(placement: PlacementSpec(compute_queues: 0))");
        assert_eq!(
            named.section_field("placement", "compute_queues"),
            at(1, 27)
        );
    }

    #[test]
    fn finds_a_field_of_a_list_element() {
        let text = "(version: 1,\n views: [\n  ConeBeam(dim: (8, 8)),\n  ConeBeam(dim: (8, 8), sad_mm: -1),\n ],\n)";
        let m = SourceMap::new(text);
        let at = |line, col| Some(Position { line, col });
        assert_eq!(m.list_item_field("views", 1, "sad_mm"), at(4, 25));
        assert_eq!(m.list_item_field("views", 0, "dim"), at(3, 12));
        // A field the element does not spell: the element; no such element: the list.
        assert_eq!(m.list_item_field("views", 0, "sad_mm"), at(3, 3));
        assert_eq!(m.list_item_field("views", 2, "sad_mm"), at(2, 2));
    }

    #[test]
    fn decodes_escapes_and_raw_identifiers() {
        let m = SourceMap::new("(nodes: {\n \"a\\u{62}\\n\\\"\": X(r#field: 1),\n \"c\": Y(),\n})");
        assert_eq!(m.node("ab\n\""), Some(Position { line: 2, col: 2 }));
        assert_eq!(
            m.node_field("ab\n\"", "field"),
            Some(Position { line: 2, col: 19 })
        );
        assert_eq!(m.node("c"), Some(Position { line: 3, col: 2 }));
    }

    #[test]
    fn unterminated_text_ends_the_tokens() {
        // Found by fuzzing: a raw string opened at the very end indexed past the text.
        for text in [
            "r#",
            "r##",
            "(x: r#\"open",
            "\"abc\\",
            "/* open /* nested",
            "\"\\u{",
            "\"\\x4",
        ] {
            SourceMap::new(text);
        }
    }
}
