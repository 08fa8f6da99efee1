//! Issue 12: a GRPO step survives a completion with absurd numbers. One completion of ten
//! controls of 1.7e308 used to score −inf and turn its group's advantages into NaN; now its
//! reward is finite and bounded, the advantages are finite, and the step is taken.

use llmctrl_lm::candle_core::{Device, Tensor};
use llmctrl_lm::{Completion, FinishReason};
use llmctrl_tasks::strategy::{expert, sample_initial_state};
use llmctrl_tasks::{Reference, Task};
use llmctrl_train::grpo::completion_logprobs;
use llmctrl_train::grpo_loss::{group_advantages, Aggregation, GrpoObjective};
use llmctrl_train::step::{clip_and_step, optimizer};

mod common;

#[test]
fn a_group_with_an_absurd_completion_takes_a_finite_step() {
    let task = Task::new("double_integrator").unwrap();
    let sys = task.system();
    let mut rng = llmctrl_tasks::dataset::record_rng(5, 0);
    let s0 = sample_initial_state(sys, &mut rng);
    let sol = expert(sys, &s0).unwrap();
    let reference = Reference::from_expert(sys, &s0, &sol.target, &sol.metrics).unwrap();
    let texts = [
        task.format_answer("Optimal.", &sol.controls),
        task.format_answer("Zero.", &[0.0; 10]),
        format!(
            "<REASONING>\nHuge.\n</REASONING>\n<CONTROLS>\n{}\n</CONTROLS>",
            ["1.7e308"; 10].join(", ")
        ),
        format!(
            "<REASONING>\nHuge.\n</REASONING>\n<CONTROLS>\n{}\n</CONTROLS>",
            ["-1e999"; 10].join(", ")
        ),
    ];
    let device = Device::Cpu;
    let corpus: Vec<String> = texts.to_vec();
    let mut policy = common::policy_of_texts(&corpus, 512);
    policy.prepare_training(None, 0).unwrap();
    let reference_model = policy.model.deep_clone().unwrap();
    let prompt = policy.prompt_ids("Control it.").unwrap();

    let rewards: Vec<f64> = texts
        .iter()
        .map(|t| task.reward(&s0, &reference, t, 0.5).total)
        .collect();
    assert!(rewards.iter().all(|r| r.is_finite()), "{rewards:?}");
    assert!(
        rewards[2] < rewards[1] && rewards[3] < rewards[1],
        "{rewards:?}"
    );
    for scale in [false, true] {
        let adv = group_advantages(&rewards, scale);
        assert!(adv.iter().all(|a| a.is_finite()), "{adv:?}");
    }
    let adv = group_advantages(&rewards, false);

    // The sampled completions' tokens, with their old log-probabilities from the policy itself.
    let mut completions: Vec<Completion> = texts
        .iter()
        .map(|t| Completion {
            tokens: policy.tok.encode(t).unwrap(),
            logprobs: Vec::new(),
            finish: FinishReason::StopString,
        })
        .collect();
    let old =
        completion_logprobs(&policy.model, &prompt, &completions, 1.0, false, &device).unwrap();
    let old_rows: Vec<Vec<f32>> = old.logprobs.to_vec2().unwrap();
    for (c, row) in completions.iter_mut().zip(&old_rows) {
        c.logprobs = row[..c.tokens.len()].to_vec();
    }
    let ref_lp = completion_logprobs(&reference_model, &prompt, &completions, 1.0, false, &device)
        .unwrap()
        .logprobs;
    let vars: Vec<_> = policy.trainable().into_iter().map(|(_, v)| v).collect();
    let before: Vec<f32> = vars[0]
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let (mut opt, _) = optimizer(&vars, 1e-3, 0.0, 0, 1).unwrap();
    let objective = GrpoObjective {
        epsilon: 0.2,
        beta: 0.05,
        aggregation: Aggregation::Grpo,
        max_completion_len: 64,
    };
    let clp =
        completion_logprobs(&policy.model, &prompt, &completions, 1.0, true, &device).unwrap();
    let adv_t = Tensor::from_vec(
        adv.iter().map(|&a| a as f32).collect::<Vec<_>>(),
        adv.len(),
        &device,
    )
    .unwrap();
    let out = objective
        .loss(
            &clp.logprobs,
            &old.logprobs,
            &ref_lp,
            &adv_t,
            &clp.mask.clone(),
        )
        .unwrap();
    let loss: f32 = out.loss.to_scalar().unwrap();
    assert!(loss.is_finite(), "loss {loss}");
    let mut grads = clp.backward(&out.loss.backward().unwrap()).unwrap();
    let norm = clip_and_step(&mut opt, &vars, &mut grads, 1.0).unwrap();
    assert!(norm.is_finite() && norm > 0.0, "gradient norm {norm}");
    let after: Vec<f32> = vars[0]
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert!(after.iter().all(|w| w.is_finite()));
    assert_ne!(before, after, "the step was not taken");
}
