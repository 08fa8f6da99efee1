//! Can the built-in model learn to copy ten numbers across a reasoning? (issue 11; rows 43-45
//! of docs/control-quality.md found that the copy of the plan's inputs into `<CONTROLS>`,
//! ~300 tokens later, is never learned from the task's own examples.)
//!
//! A synthetic task, trained from scratch with the pretraining optimizer: an `Inputs:` line of
//! ten random values written as the answer writes controls, a filler of 0 to `--max-lines`
//! lines that hold other numbers (the distractors a reasoning holds), then `<CONTROLS>` with
//! the same values, the copy alone in the loss. Every `--eval-every` steps it prints, on held-out
//! examples, the copy's mean NLL per token and the share of copied tokens (and of whole
//! examples) the model predicts with p > 0.5 (a lower bound on greedy accuracy), split by
//! distance.
//!
//! ```text
//! cargo run --release -p llmctrl-train --example copy_probe -- --steps 400 --batch 32
//! ```

use candle_core::Device;
use llmctrl_lm::TinySpec;
use llmctrl_train::example::{Example, Role};
use llmctrl_train::nll::completion_nll_grads;
use llmctrl_train::packing::pack;
use llmctrl_train::policy::Policy;
use llmctrl_train::step::{clip_and_step, mix_seed, optimizer, unit_draw};

struct Args {
    steps: usize,
    batch: usize,
    lr: f64,
    max_lines: usize,
    eval_every: usize,
    /// Tag the inputs by position (`u1=-0.699`) in both places.
    indexed: bool,
    seed: u64,
}

fn parse_args() -> Args {
    let mut a = Args {
        steps: 400,
        batch: 32,
        lr: 2e-3,
        max_lines: 20,
        eval_every: 50,
        indexed: false,
        seed: 0,
    };
    let argv: Vec<String> = std::env::args().skip(1).collect();
    let mut i = 0;
    while i < argv.len() {
        let v = || argv.get(i + 1).cloned().unwrap_or_default();
        match argv[i].as_str() {
            "--steps" => a.steps = v().parse().expect("--steps N"),
            "--batch" => a.batch = v().parse().expect("--batch N"),
            "--lr" => a.lr = v().parse().expect("--lr X"),
            "--max-lines" => a.max_lines = v().parse().expect("--max-lines N"),
            "--eval-every" => a.eval_every = v().parse().expect("--eval-every N"),
            "--seed" => a.seed = v().parse().expect("--seed N"),
            "--indexed" => {
                a.indexed = true;
                i += 1;
                continue;
            }
            other => panic!("unknown argument {other}"),
        }
        i += 2;
    }
    a
}

fn value(seed: u64, i: u64, stream: u64) -> String {
    // Controls of the double integrator: |u| mostly below 1, three decimals.
    let x = (unit_draw(seed, i, stream) * 2.0 - 1.0) * 1.2;
    format!("{x:.3}")
}

/// One example's text: (head read, copy scored), and its filler's line count.
fn example_text(seed: u64, i: u64, max_lines: usize, indexed: bool) -> (String, String, usize) {
    let values: Vec<String> = (0..10).map(|k| value(seed, i, 100 + k)).collect();
    let list = |vals: &[String]| {
        if indexed {
            vals.iter()
                .enumerate()
                .map(|(k, v)| format!("u{}={v}", k + 1))
                .collect::<Vec<_>>()
                .join(", ")
        } else {
            vals.join(", ")
        }
    };
    let lines = (unit_draw(seed, i, 1) * (max_lines + 1) as f64) as usize;
    let mut head = format!("<REASONING>\nInputs: {}\n", list(&values));
    const WORDS: [&str; 8] = [
        "The state moves toward the target",
        "Predicted position",
        "The velocity decays to",
        "At this step the command is",
        "Energy estimate",
        "Check the bound of",
        "A smooth profile gives",
        "The error after the step is",
    ];
    for l in 0..lines {
        let w = WORDS[(mix_seed(seed, i, 200 + l as u64) % 8) as usize];
        let a = value(seed, i, 300 + l as u64);
        let b = value(seed, i, 400 + l as u64);
        head.push_str(&format!("{w} x = {a} and v = {b} at step {}.\n", l % 10));
    }
    head.push_str("</REASONING>\n<CONTROLS>\n");
    let copy = format!("{}\n</CONTROLS>", list(&values));
    (head, copy, lines)
}

fn examples(
    policy: &Policy,
    seed: u64,
    range: std::ops::Range<u64>,
    a: &Args,
) -> Vec<(Example, usize)> {
    range
        .map(|i| {
            let (head, copy, lines) = example_text(seed, i, a.max_lines, a.indexed);
            let head_ids = policy.tok.encode(&head).expect("encode");
            let copy_ids = policy.tok.encode(&copy).expect("encode");
            let e = Example::from_segments(head_ids, vec![(copy_ids, Role::Answer)], policy.eos());
            (e, lines)
        })
        .collect()
}

fn main() {
    let a = parse_args();
    let device = Device::Cpu;
    // The tokenizer learns from texts of the task (digits stay single tokens).
    let corpus: Vec<String> = (0..2000)
        .map(|i| {
            let (h, c, _) = example_text(a.seed ^ 0xC0FFEE, i, a.max_lines, a.indexed);
            h + &c
        })
        .collect();
    // Row 37's narrower model.
    let spec = TinySpec {
        hidden_size: 192,
        intermediate_size: 576,
        head_dim: 48,
        ..TinySpec::default()
    };
    let mut policy = Policy::tiny_with(&corpus, &spec, a.seed, &device).expect("model");
    policy.prepare_training(None, a.seed).expect("trainable");
    let vars: Vec<_> = policy.trainable().into_iter().map(|(_, v)| v).collect();
    let (mut opt, sched) = optimizer(&vars, a.lr, 0.01, 30, a.steps).expect("optimizer");
    let held_out = examples(&policy, a.seed + 1, 0..64, &a);
    let started = std::time::Instant::now();
    for step in 0..=a.steps {
        if step % a.eval_every == 0 || step == a.steps {
            report(
                &policy,
                &held_out,
                step,
                started.elapsed().as_secs_f64(),
                a.max_lines,
            );
        }
        if step == a.steps {
            break;
        }
        let base = (step * a.batch) as u64;
        let batch = examples(&policy, a.seed + 2, base..base + a.batch as u64, &a);
        let refs: Vec<&Example> = batch.iter().map(|(e, _)| e).collect();
        opt.set_lr(sched.lr(step));
        let (_, _, mut grads) =
            completion_nll_grads(&policy.model, &refs, None, 1.0, 1.0).expect("pass");
        clip_and_step(&mut opt, &vars, &mut grads, 1.0).expect("step");
    }
}

fn report(policy: &Policy, held_out: &[(Example, usize)], step: usize, secs: f64, max: usize) {
    // Thirds of the distance: near, middle, far.
    let mut nll = [0.0f64; 3];
    let mut sure = [0usize; 3];
    let mut tokens = [0usize; 3];
    let mut whole = [0usize; 3];
    let mut count = [0usize; 3];
    for (e, lines) in held_out {
        let bin = (lines * 3 / (max + 1)).min(2);
        let (batch, scored) = pack(&[e]);
        let (lp, _) = policy
            .model
            .token_logprobs(&batch, &scored, 1.0, None, false)
            .expect("forward");
        // The copy's values (all but the closing tag and EOS).
        let values = &lp[..lp.len().saturating_sub(3)];
        nll[bin] -= values.iter().map(|&x| x as f64).sum::<f64>();
        let ok = values.iter().filter(|&&x| x > (0.5f32).ln()).count();
        sure[bin] += ok;
        tokens[bin] += values.len();
        whole[bin] += usize::from(ok == values.len());
        count[bin] += 1;
    }
    let cells: Vec<String> = (0..3)
        .map(|b| {
            format!(
                "nll {:.3} tok {:.0}% ex {}/{}",
                nll[b] / tokens[b].max(1) as f64,
                100.0 * sure[b] as f64 / tokens[b].max(1) as f64,
                whole[b],
                count[b]
            )
        })
        .collect();
    println!(
        "step {step:4} {secs:6.0}s | near: {} | mid: {} | far: {}",
        cells[0], cells[1], cells[2]
    );
}
