//! What the reasoning speaks about ([`Context`]) and the tools it is written with: the seeded
//! choice among phrasings ([`Writer`]), sections of sentences that must stay or may go, and
//! the fit to the length.

use llmctrl_control::cost::Metrics;
use llmctrl_control::rollout::Trajectory;
use llmctrl_control::system::System;
use rand::RngExt;

use crate::answer::{fmt_fixed, word_count};
use crate::strategy::{Strategy, Variant};

/// Everything the reasoning may speak about.
pub struct Context<'a> {
    pub sys: &'a dyn System,
    pub s0: &'a [f64],
    pub target: &'a [f64],
    pub strategy: Strategy,
    pub variant: Variant,
    pub params: &'a [(String, f64)],
    /// Simulation of the demonstrated (written) controls.
    pub trajectory: &'a Trajectory,
    pub metrics: &'a Metrics,
    /// Metrics of zero control from the same start.
    pub zero: &'a Metrics,
    /// Metrics of the optimal expert from the same start.
    pub expert: &'a Metrics,
}

pub(super) fn f4(x: f64) -> String {
    fmt_fixed(x, 4)
}

pub(super) fn f2(x: f64) -> String {
    fmt_fixed(x, 2)
}

pub(super) fn param(params: &[(String, f64)], name: &str) -> f64 {
    params.iter().find(|(n, _)| n == name).map_or(0.0, |p| p.1)
}

pub(super) struct Writer<'r, R: rand::Rng + ?Sized> {
    pub(super) rng: &'r mut R,
}

impl<R: rand::Rng + ?Sized> Writer<'_, R> {
    pub(super) fn pick(&mut self, options: Vec<String>) -> String {
        let i = self.rng.random_range(0..options.len());
        options.into_iter().nth(i).unwrap_or_default()
    }
    pub(super) fn coin(&mut self, p: f64) -> bool {
        self.rng.random_bool(p)
    }
}

/// A piece of the text: sentences that must stay, and sentences that may go to fit the length.
pub(super) struct Section {
    pub(super) header: Option<String>,
    pub(super) bullets: bool,
    pub(super) core: Vec<String>,
    pub(super) optional: Vec<String>,
}

impl Section {
    pub(super) fn new(header: Option<String>, bullets: bool) -> Self {
        Self {
            header,
            bullets,
            core: Vec::new(),
            optional: Vec::new(),
        }
    }

    pub(super) fn render(&self, optional: usize) -> String {
        let lines = self.core.iter().chain(self.optional.iter().take(optional));
        let body = if self.bullets {
            lines
                .map(|l| format!("- {l}"))
                .collect::<Vec<_>>()
                .join("\n")
        } else {
            lines.cloned().collect::<Vec<_>>().join(" ")
        };
        match &self.header {
            Some(h) => format!("{h}\n{body}"),
            None => body,
        }
    }
}

pub(super) fn render(sections: &[Section], keep: &[usize]) -> String {
    sections
        .iter()
        .zip(keep)
        .map(|(s, &k)| s.render(k))
        .filter(|s| !s.trim().is_empty())
        .collect::<Vec<_>>()
        .join("\n\n")
}

/// Keeps optional sentences, dropping them from the last section backwards, until the text
/// fits `max_words`.
pub(super) fn fit(sections: &[Section], max_words: usize) -> String {
    let mut keep: Vec<usize> = sections.iter().map(|s| s.optional.len()).collect();
    let mut text = render(sections, &keep);
    let mut i = sections.len();
    while word_count(&text) > max_words && i > 0 {
        if keep[i - 1] == 0 {
            i -= 1;
            continue;
        }
        keep[i - 1] -= 1;
        text = render(sections, &keep);
    }
    text
}
