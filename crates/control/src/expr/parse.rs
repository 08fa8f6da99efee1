//! Tokeniser and recursive-descent parser: expression text to a syntax tree whose names are
//! already resolved against the [`Scope`] (so an unknown name is reported where it is written).

use std::ops::Range;

use super::{Binding, ExprErrorKind, Func, Scope};

/// Nesting limit: a parse recursion per level, and user text must not overflow the stack.
const MAX_DEPTH: usize = 200;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Tok<'a> {
    Num(f64),
    Name(&'a str),
    Plus,
    Minus,
    Star,
    Slash,
    Caret,
    LParen,
    RParen,
    Comma,
    End,
}

impl Tok<'_> {
    fn describe(&self) -> String {
        match self {
            Tok::Num(x) => format!("the number `{x}`"),
            Tok::Name(n) => format!("the name `{n}`"),
            Tok::Plus => "`+`".into(),
            Tok::Minus => "`-`".into(),
            Tok::Star => "`*`".into(),
            Tok::Slash => "`/`".into(),
            Tok::Caret => "`^`".into(),
            Tok::LParen => "`(`".into(),
            Tok::RParen => "`)`".into(),
            Tok::Comma => "`,`".into(),
            Tok::End => "the end of the expression".into(),
        }
    }
}

/// A parse failure at a byte offset of the text.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ParseError {
    pub offset: usize,
    pub kind: ExprErrorKind,
}

fn syntax(offset: usize, expected: &'static str, found: String) -> ParseError {
    ParseError {
        offset,
        kind: ExprErrorKind::Syntax { expected, found },
    }
}

/// Splits `src` into tokens with their byte ranges; the last token is always `End`.
fn tokenize(src: &str) -> Result<Vec<(Tok<'_>, Range<usize>)>, ParseError> {
    let bytes = src.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < bytes.len() {
        let c = bytes[i];
        let start = i;
        let single = match c {
            b'+' => Some(Tok::Plus),
            b'-' => Some(Tok::Minus),
            b'*' => Some(Tok::Star),
            b'/' => Some(Tok::Slash),
            b'^' => Some(Tok::Caret),
            b'(' => Some(Tok::LParen),
            b')' => Some(Tok::RParen),
            b',' => Some(Tok::Comma),
            _ => None,
        };
        if let Some(tok) = single {
            out.push((tok, start..start + 1));
            i += 1;
        } else if c.is_ascii_whitespace() {
            i += 1;
        } else if c.is_ascii_digit() || c == b'.' {
            // digits [. digits] [(e|E) [+|-] digits]
            while i < bytes.len() && bytes[i].is_ascii_digit() {
                i += 1;
            }
            if i < bytes.len() && bytes[i] == b'.' {
                i += 1;
                while i < bytes.len() && bytes[i].is_ascii_digit() {
                    i += 1;
                }
            }
            if i < bytes.len() && (bytes[i] == b'e' || bytes[i] == b'E') {
                let mut j = i + 1;
                if j < bytes.len() && (bytes[j] == b'+' || bytes[j] == b'-') {
                    j += 1;
                }
                // `2e` followed by no digits is `2` times the constant `e`... which reads as
                // a typo either way; only a full exponent joins the number.
                if j < bytes.len() && bytes[j].is_ascii_digit() {
                    i = j;
                    while i < bytes.len() && bytes[i].is_ascii_digit() {
                        i += 1;
                    }
                }
            }
            let text = &src[start..i];
            // Rust's parser rounds correctly, so `0.1` here is the same f64 as `0.1` in code.
            let value: f64 = text
                .parse()
                .map_err(|_| syntax(start, "a number", format!("`{text}`")))?;
            out.push((Tok::Num(value), start..i));
        } else if c.is_ascii_alphabetic() || c == b'_' {
            while i < bytes.len() && (bytes[i].is_ascii_alphanumeric() || bytes[i] == b'_') {
                i += 1;
            }
            out.push((Tok::Name(&src[start..i]), start..i));
        } else {
            let ch = src[start..].chars().next().unwrap_or('?');
            return Err(syntax(
                start,
                "a number, a name, an operator (+ - * / ^), `(`, `)` or `,`",
                format!("the character `{ch}`"),
            ));
        }
    }
    out.push((Tok::End, src.len()..src.len()));
    Ok(out)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum BinOp {
    Add,
    Sub,
    Mul,
    Div,
    Pow,
}

/// A syntax tree node and the bytes of the text it came from.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Node {
    pub kind: NodeKind,
    pub span: Range<usize>,
}

#[derive(Debug, Clone, PartialEq)]
pub(crate) enum NodeKind {
    Num(f64),
    Var(Binding),
    Neg(Box<Node>),
    Bin(BinOp, Box<Node>, Box<Node>),
    Call(Func, Vec<Node>),
}

struct Parser<'a, 's> {
    toks: Vec<(Tok<'a>, Range<usize>)>,
    pos: usize,
    scope: &'s Scope,
    depth: usize,
}

/// Parses `src` with its names resolved in `scope`.
pub(crate) fn parse(src: &str, scope: &Scope) -> Result<Node, ParseError> {
    let mut p = Parser {
        toks: tokenize(src)?,
        pos: 0,
        scope,
        depth: 0,
    };
    if p.peek() == Tok::End {
        return Err(syntax(0, "an expression", "nothing".into()));
    }
    let node = p.sum()?;
    match p.peek() {
        Tok::End => Ok(node),
        Tok::RParen => Err(syntax(
            p.offset(),
            "an operator or the end of the expression",
            "an unmatched `)`".into(),
        )),
        t => Err(syntax(
            p.offset(),
            "an operator (+ - * / ^) or the end of the expression",
            t.describe(),
        )),
    }
}

impl<'a> Parser<'a, '_> {
    fn peek(&self) -> Tok<'a> {
        self.toks[self.pos].0
    }

    fn offset(&self) -> usize {
        self.toks[self.pos].1.start
    }

    fn bump(&mut self) -> (Tok<'a>, Range<usize>) {
        let t = self.toks[self.pos].clone();
        if self.pos + 1 < self.toks.len() {
            self.pos += 1;
        }
        t
    }

    fn enter(&mut self) -> Result<(), ParseError> {
        self.depth += 1;
        if self.depth > MAX_DEPTH {
            return Err(ParseError {
                offset: self.offset(),
                kind: ExprErrorKind::TooDeep,
            });
        }
        Ok(())
    }

    fn sum(&mut self) -> Result<Node, ParseError> {
        let mut lhs = self.product()?;
        loop {
            let op = match self.peek() {
                Tok::Plus => BinOp::Add,
                Tok::Minus => BinOp::Sub,
                _ => return Ok(lhs),
            };
            self.bump();
            let rhs = self.product()?;
            lhs = bin(op, lhs, rhs);
        }
    }

    fn product(&mut self) -> Result<Node, ParseError> {
        let mut lhs = self.unary()?;
        loop {
            let op = match self.peek() {
                Tok::Star => BinOp::Mul,
                Tok::Slash => BinOp::Div,
                _ => return Ok(lhs),
            };
            self.bump();
            let rhs = self.unary()?;
            lhs = bin(op, lhs, rhs);
        }
    }

    fn unary(&mut self) -> Result<Node, ParseError> {
        self.enter()?;
        let node = match self.peek() {
            Tok::Minus => {
                let (_, r) = self.bump();
                let inner = self.unary()?;
                let span = r.start..inner.span.end;
                Node {
                    kind: NodeKind::Neg(Box::new(inner)),
                    span,
                }
            }
            Tok::Plus => {
                self.bump();
                self.unary()?
            }
            _ => self.power()?,
        };
        self.depth -= 1;
        Ok(node)
    }

    fn power(&mut self) -> Result<Node, ParseError> {
        let base = self.atom()?;
        if self.peek() == Tok::Caret {
            self.bump();
            let exponent = self.unary()?;
            return Ok(bin(BinOp::Pow, base, exponent));
        }
        Ok(base)
    }

    fn atom(&mut self) -> Result<Node, ParseError> {
        let (tok, span) = self.bump();
        match tok {
            Tok::Num(x) => Ok(Node {
                kind: NodeKind::Num(x),
                span,
            }),
            Tok::Name(name) if self.peek() == Tok::LParen => self.call(name, span),
            Tok::Name(name) => {
                if let Some(b) = self.scope.get(name) {
                    Ok(Node {
                        kind: NodeKind::Var(b),
                        span,
                    })
                } else if Func::by_name(name).is_some() {
                    Err(syntax(
                        span.end,
                        "`(` after a function name",
                        self.peek().describe(),
                    ))
                } else {
                    Err(ParseError {
                        offset: span.start,
                        kind: ExprErrorKind::UnknownName {
                            name: name.to_string(),
                            suggestion: self.scope.suggestion(name),
                        },
                    })
                }
            }
            Tok::LParen => {
                self.enter()?;
                let mut inner = self.sum()?;
                self.depth -= 1;
                let end = self.expect_close(span.start)?;
                // The parentheses belong to the sub-expression, so errors quote `(x*y)`.
                inner.span = span.start..end;
                Ok(inner)
            }
            t => Err(syntax(span.start, "a number, a name or `(`", t.describe())),
        }
    }

    /// `name(args)` with the `(` next; checks the function exists and its arity.
    fn call(&mut self, name: &str, name_span: Range<usize>) -> Result<Node, ParseError> {
        let Some(func) = Func::by_name(name) else {
            let kind = if self.scope.get(name).is_some() {
                ExprErrorKind::NotAFunction { name: name.into() }
            } else {
                ExprErrorKind::UnknownFunction { name: name.into() }
            };
            return Err(ParseError {
                offset: name_span.start,
                kind,
            });
        };
        let (_, open) = self.bump();
        self.enter()?;
        let mut args = Vec::new();
        if self.peek() != Tok::RParen {
            loop {
                args.push(self.sum()?);
                if self.peek() != Tok::Comma {
                    break;
                }
                self.bump();
            }
        }
        self.depth -= 1;
        let end = self.expect_close(open.start)?;
        if args.len() != func.arity() {
            return Err(ParseError {
                offset: name_span.start,
                kind: ExprErrorKind::Arity {
                    func: func.name(),
                    expected: func.arity(),
                    got: args.len(),
                },
            });
        }
        Ok(Node {
            kind: NodeKind::Call(func, args),
            span: name_span.start..end,
        })
    }

    /// Consumes the `)` that closes the `(` at `open`; returns the end of the `)`.
    fn expect_close(&mut self, open: usize) -> Result<usize, ParseError> {
        match self.peek() {
            Tok::RParen => Ok(self.bump().1.end),
            Tok::End => Err(syntax(
                self.offset(),
                "`)` to close the `(`",
                format!("the end of the expression (the `(` is at byte {open})"),
            )),
            t => Err(syntax(
                self.offset(),
                "an operator, `,` or `)`",
                t.describe(),
            )),
        }
    }
}

fn bin(op: BinOp, lhs: Node, rhs: Node) -> Node {
    let span = lhs.span.start..rhs.span.end;
    Node {
        kind: NodeKind::Bin(op, Box::new(lhs), Box::new(rhs)),
        span,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scope() -> Scope {
        let mut s = Scope::new(2, 1);
        s.bind("x", Binding::State(0));
        s.bind("v", Binding::State(1));
        s.bind("u", Binding::Control(0));
        s.bind("k", Binding::Value(2.0));
        s
    }

    fn err(src: &str) -> ParseError {
        parse(src, &scope()).unwrap_err()
    }

    #[test]
    fn numbers_take_every_written_form() {
        let toks = tokenize("1 2.5 .5 3e2 4E-1 6.02e+23").unwrap();
        let nums: Vec<f64> = toks
            .iter()
            .filter_map(|(t, _)| match t {
                Tok::Num(x) => Some(*x),
                _ => None,
            })
            .collect();
        assert_eq!(nums, vec![1.0, 2.5, 0.5, 300.0, 0.4, 6.02e23]);
    }

    #[test]
    fn power_binds_tighter_than_unary_minus_and_is_right_associative() {
        // -x^2 is -(x^2).
        let n = parse("-x^2", &scope()).unwrap();
        assert!(matches!(n.kind, NodeKind::Neg(ref inner)
            if matches!(inner.kind, NodeKind::Bin(BinOp::Pow, _, _))));
        // 2^3^2 is 2^(3^2).
        let n = parse("2^3^2", &scope()).unwrap();
        let NodeKind::Bin(BinOp::Pow, lhs, rhs) = n.kind else {
            panic!("not a power")
        };
        assert_eq!(lhs.kind, NodeKind::Num(2.0));
        assert!(matches!(rhs.kind, NodeKind::Bin(BinOp::Pow, _, _)));
        // a - b - c is (a - b) - c.
        let n = parse("x - v - u", &scope()).unwrap();
        let NodeKind::Bin(BinOp::Sub, lhs, _) = n.kind else {
            panic!("not a difference")
        };
        assert!(matches!(lhs.kind, NodeKind::Bin(BinOp::Sub, _, _)));
    }

    #[test]
    fn errors_point_at_the_offending_token() {
        let e = err("x + * v");
        assert_eq!(e.offset, 4);
        assert!(
            matches!(e.kind, ExprErrorKind::Syntax { expected, .. } if expected.contains("a number"))
        );
        let e = err("x + omega");
        assert_eq!(e.offset, 4);
        assert!(matches!(e.kind, ExprErrorKind::UnknownName { ref name, .. } if name == "omega"));
        let e = err("atan2(x)");
        assert_eq!(e.offset, 0);
        assert_eq!(
            e.kind,
            ExprErrorKind::Arity {
                func: "atan2",
                expected: 2,
                got: 1
            }
        );
        let e = err("sin(x, v)");
        assert!(matches!(e.kind, ExprErrorKind::Arity { got: 2, .. }));
        let e = err("(x + v");
        assert_eq!(e.offset, 6);
        let e = err("x + v)");
        assert_eq!(e.offset, 5);
        let e = err("x $ v");
        assert_eq!(e.offset, 2);
        let e = err("foo(x)");
        assert!(matches!(e.kind, ExprErrorKind::UnknownFunction { .. }));
        let e = err("x(v)");
        assert!(matches!(e.kind, ExprErrorKind::NotAFunction { .. }));
        let e = err("sin + x");
        assert!(
            matches!(e.kind, ExprErrorKind::Syntax { expected, .. } if expected.contains("`(`"))
        );
        assert!(matches!(err("").kind, ExprErrorKind::Syntax { .. }));
        assert!(matches!(err("x v").kind, ExprErrorKind::Syntax { .. }));
    }

    #[test]
    fn deep_nesting_is_an_error_not_a_stack_overflow() {
        let src = format!("{}x{}", "(".repeat(5000), ")".repeat(5000));
        assert_eq!(err(&src).kind, ExprErrorKind::TooDeep);
        let src = format!("{}x", "-".repeat(5000));
        assert_eq!(err(&src).kind, ExprErrorKind::TooDeep);
    }
}
