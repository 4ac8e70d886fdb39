//! The small part of Python's literal syntax that a `.npy` header uses: a dict of strings, booleans,
//! integers, tuples and lists, as `ast.literal_eval` would read it.

use std::fmt;

/// A parsed Python literal.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum Literal {
    Str(String),
    Bool(bool),
    None,
    Int(i128),
    Tuple(Vec<Literal>),
    List(Vec<Literal>),
    Dict(Vec<(Literal, Literal)>),
}

impl fmt::Display for Literal {
    /// Python-like `repr`, used in error messages.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fn items(f: &mut fmt::Formatter<'_>, items: &[Literal]) -> fmt::Result {
            for (i, item) in items.iter().enumerate() {
                if i > 0 {
                    f.write_str(", ")?;
                }
                write!(f, "{item}")?;
            }
            Ok(())
        }
        match self {
            Literal::Str(s) => write!(f, "'{s}'"),
            Literal::Bool(true) => f.write_str("True"),
            Literal::Bool(false) => f.write_str("False"),
            Literal::None => f.write_str("None"),
            Literal::Int(n) => write!(f, "{n}"),
            Literal::Tuple(values) => {
                f.write_str("(")?;
                items(f, values)?;
                if values.len() == 1 {
                    f.write_str(",")?;
                }
                f.write_str(")")
            }
            Literal::List(values) => {
                f.write_str("[")?;
                items(f, values)?;
                f.write_str("]")
            }
            Literal::Dict(entries) => {
                f.write_str("{")?;
                for (i, (key, value)) in entries.iter().enumerate() {
                    if i > 0 {
                        f.write_str(", ")?;
                    }
                    write!(f, "{key}: {value}")?;
                }
                f.write_str("}")
            }
        }
    }
}

/// Why a header is not a literal, and where (character offset into the header text).
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct SyntaxError {
    pub position: usize,
    pub reason: String,
}

/// Nesting deeper than this is refused rather than recursed into (headers nest two levels).
const MAX_DEPTH: usize = 32;

/// Parses one literal that spans the whole text (surrounding whitespace allowed).
pub(crate) fn parse_literal(text: &str) -> Result<Literal, SyntaxError> {
    let mut parser = Parser {
        chars: text.chars().collect(),
        position: 0,
    };
    let value = parser.value(0)?;
    parser.skip_whitespace();
    if let Some(c) = parser.peek() {
        return Err(parser.error(format!("unexpected {c:?} after the end of the literal")));
    }
    Ok(value)
}

struct Parser {
    chars: Vec<char>,
    position: usize,
}

impl Parser {
    fn peek(&self) -> Option<char> {
        self.chars.get(self.position).copied()
    }

    fn bump(&mut self) -> Option<char> {
        let c = self.peek()?;
        self.position += 1;
        Some(c)
    }

    fn error(&self, reason: impl Into<String>) -> SyntaxError {
        SyntaxError {
            position: self.position,
            reason: reason.into(),
        }
    }

    fn skip_whitespace(&mut self) {
        while matches!(self.peek(), Some(' ' | '\t' | '\n' | '\r' | '\x0c')) {
            self.position += 1;
        }
    }

    fn value(&mut self, depth: usize) -> Result<Literal, SyntaxError> {
        if depth > MAX_DEPTH {
            return Err(self.error("literal is nested too deeply"));
        }
        self.skip_whitespace();
        match self.peek() {
            None => Err(self.error("unexpected end of header")),
            Some('\'' | '"') => self.string().map(Literal::Str),
            Some('(') => self.parenthesised(depth),
            Some('[') => {
                self.position += 1;
                self.sequence(']', depth).map(|(values, _)| Literal::List(values))
            }
            Some('{') => self.dict(depth),
            Some(c) if c.is_ascii_digit() || c == '-' || c == '+' => self.integer(),
            Some(c) if c.is_ascii_alphabetic() || c == '_' => self.name(),
            Some(c) => Err(self.error(format!("unexpected {c:?}"))),
        }
    }

    fn string(&mut self) -> Result<String, SyntaxError> {
        let start = self.position;
        let Some(quote) = self.bump() else {
            return Err(self.error("expected a string"));
        };
        let mut out = String::new();
        loop {
            match self.bump() {
                None | Some('\n') => {
                    self.position = start;
                    return Err(self.error("unterminated string"));
                }
                Some(c) if c == quote => return Ok(out),
                Some('\\') => match self.bump() {
                    Some(c @ ('\\' | '\'' | '"')) => out.push(c),
                    Some(c) => {
                        self.position -= 2;
                        return Err(self.error(format!("unsupported escape sequence \\{c} in a string")));
                    }
                    None => return Err(self.error("unterminated string")),
                },
                Some(c) => out.push(c),
            }
        }
    }

    /// `(x)` is just `x` in Python; `()`, `(x,)` and `(x, y)` are tuples.
    fn parenthesised(&mut self, depth: usize) -> Result<Literal, SyntaxError> {
        self.position += 1;
        let (mut values, trailing_comma) = self.sequence(')', depth)?;
        if values.len() == 1 && !trailing_comma {
            return Ok(values.remove(0));
        }
        Ok(Literal::Tuple(values))
    }

    /// Comma-separated values up to `close` (the opening bracket is consumed). Returns whether the
    /// last value was followed by a comma.
    fn sequence(&mut self, close: char, depth: usize) -> Result<(Vec<Literal>, bool), SyntaxError> {
        let mut values = Vec::new();
        let mut trailing_comma = false;
        loop {
            self.skip_whitespace();
            if self.peek() == Some(close) {
                self.position += 1;
                return Ok((values, trailing_comma));
            }
            if !values.is_empty() && !trailing_comma {
                return Err(self.error(format!("expected ',' or '{close}'")));
            }
            values.push(self.value(depth + 1)?);
            self.skip_whitespace();
            trailing_comma = self.peek() == Some(',');
            if trailing_comma {
                self.position += 1;
            }
        }
    }

    fn dict(&mut self, depth: usize) -> Result<Literal, SyntaxError> {
        self.position += 1;
        let mut entries = Vec::new();
        let mut after_comma = true;
        loop {
            self.skip_whitespace();
            if self.peek() == Some('}') {
                self.position += 1;
                return Ok(Literal::Dict(entries));
            }
            if !after_comma {
                return Err(self.error("expected ',' or '}'"));
            }
            let key = self.value(depth + 1)?;
            self.skip_whitespace();
            if self.peek() != Some(':') {
                return Err(self.error("expected ':' after a dict key"));
            }
            self.position += 1;
            let value = self.value(depth + 1)?;
            entries.push((key, value));
            self.skip_whitespace();
            after_comma = self.peek() == Some(',');
            if after_comma {
                self.position += 1;
            }
        }
    }

    /// A decimal integer; a trailing `L` (Python 2 long, found in old headers) is accepted.
    fn integer(&mut self) -> Result<Literal, SyntaxError> {
        let start = self.position;
        let negative = match self.peek() {
            Some('-') => {
                self.position += 1;
                true
            }
            Some('+') => {
                self.position += 1;
                false
            }
            _ => false,
        };
        self.skip_whitespace();
        let mut magnitude: i128 = 0;
        let mut digits = 0usize;
        while let Some(c) = self.peek() {
            let Some(digit) = c.to_digit(10) else { break };
            magnitude = magnitude
                .checked_mul(10)
                .and_then(|m| m.checked_add(i128::from(digit)))
                .ok_or_else(|| SyntaxError {
                    position: start,
                    reason: "integer is too large".into(),
                })?;
            digits += 1;
            self.position += 1;
        }
        if digits == 0 {
            return Err(self.error("expected a digit"));
        }
        if matches!(self.peek(), Some('L' | 'l')) {
            self.position += 1;
        }
        if matches!(self.peek(), Some(c) if c.is_ascii_alphanumeric() || c == '.' || c == '_') {
            return Err(self.error("only plain decimal integers are supported"));
        }
        Ok(Literal::Int(if negative { -magnitude } else { magnitude }))
    }

    fn name(&mut self) -> Result<Literal, SyntaxError> {
        let start = self.position;
        while matches!(self.peek(), Some(c) if c.is_ascii_alphanumeric() || c == '_') {
            self.position += 1;
        }
        let name: String = self.chars[start..self.position].iter().collect();
        match name.as_str() {
            "True" => Ok(Literal::Bool(true)),
            "False" => Ok(Literal::Bool(false)),
            "None" => Ok(Literal::None),
            _ => {
                self.position = start;
                Err(self.error(format!(
                    "unexpected name {name:?} (only True, False and None are literals)"
                )))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn int(n: i128) -> Literal {
        Literal::Int(n)
    }

    fn s(text: &str) -> Literal {
        Literal::Str(text.into())
    }

    #[test]
    fn parses_numpy_header_dict() {
        let text = "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }          \n";
        let expected = Literal::Dict(vec![
            (s("descr"), s("<f4")),
            (s("fortran_order"), Literal::Bool(false)),
            (s("shape"), Literal::Tuple(vec![int(2), int(3)])),
        ]);
        assert_eq!(parse_literal(text), Ok(expected));
    }

    #[test]
    fn tuple_forms() {
        assert_eq!(parse_literal("()"), Ok(Literal::Tuple(vec![])));
        assert_eq!(parse_literal("(5,)"), Ok(Literal::Tuple(vec![int(5)])));
        assert_eq!(parse_literal("( 5 , )"), Ok(Literal::Tuple(vec![int(5)])));
        assert_eq!(
            parse_literal("(5)"),
            Ok(int(5)),
            "(5) is a parenthesised int, not a tuple"
        );
        assert_eq!(
            parse_literal("(1,2,3)"),
            Ok(Literal::Tuple(vec![int(1), int(2), int(3)]))
        );
        assert_eq!(
            parse_literal("(1, 2, 3,)"),
            Ok(Literal::Tuple(vec![int(1), int(2), int(3)]))
        );
        assert_eq!(parse_literal("[1, 2]"), Ok(Literal::List(vec![int(1), int(2)])));
    }

    #[test]
    fn strings_quotes_and_whitespace() {
        assert_eq!(parse_literal("\"<i4\""), Ok(s("<i4")));
        assert_eq!(parse_literal("  '|u1'\n\t "), Ok(s("|u1")));
        assert_eq!(parse_literal(r"'a\'b'"), Ok(s("a'b")));
        assert_eq!(
            parse_literal("{\"descr\":\"<f4\",\"fortran_order\":True,\"shape\":(3,4)}"),
            Ok(Literal::Dict(vec![
                (s("descr"), s("<f4")),
                (s("fortran_order"), Literal::Bool(true)),
                (s("shape"), Literal::Tuple(vec![int(3), int(4)])),
            ]))
        );
    }

    #[test]
    fn python2_long_suffix() {
        assert_eq!(
            parse_literal("(3L, 4L)"),
            Ok(Literal::Tuple(vec![int(3), int(4)]))
        );
    }

    #[test]
    fn negative_integers_parse_and_display() {
        assert_eq!(
            parse_literal("(-1, 2)"),
            Ok(Literal::Tuple(vec![int(-1), int(2)]))
        );
        assert_eq!(Literal::Tuple(vec![int(-1)]).to_string(), "(-1,)");
    }

    #[test]
    fn syntax_errors_say_where() {
        let error = parse_literal("{'descr' '<f4'}").err();
        assert_eq!(error.map(|e| e.position), Some(9));
        assert!(parse_literal("{'a': 1 'b': 2}").is_err());
        assert!(parse_literal("(1 2)").is_err());
        assert!(parse_literal("'unterminated").is_err());
        assert!(parse_literal("{'a': 1}}").is_err());
        assert!(parse_literal("{'a': true}").is_err());
        assert!(parse_literal("(1.5,)").is_err());
        assert!(parse_literal("(0x10,)").is_err());
        assert!(parse_literal("").is_err());
        assert!(parse_literal("(99999999999999999999999999999999999999999,)").is_err());
        let deep = format!("{}{}", "(".repeat(100), ")".repeat(100));
        assert!(parse_literal(&deep).is_err());
    }

    #[test]
    fn display_is_python_repr() {
        let value = parse_literal("{'descr': [('x', '<f4')], 'shape': (2,), 'f': None}");
        assert_eq!(
            value.map(|v| v.to_string()),
            Ok("{'descr': [('x', '<f4')], 'shape': (2,), 'f': None}".to_string())
        );
    }
}
