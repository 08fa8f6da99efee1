use super::*;
use crate::grpo_loss::Aggregation;

#[test]
fn defaults_are_the_papers_tables() {
    let s = SftConfig::default();
    assert_eq!(
        (
            s.lr,
            s.warmup_steps,
            s.batch_size,
            s.max_seq_len,
            s.grad_clip
        ),
        (2e-4, 50, 4, 1024, 1.0)
    );
    let g = GrpoConfig::default();
    assert_eq!(
        (g.lr, g.warmup_steps, g.states_per_step, g.group_size),
        (1e-6, 100, 1, 8)
    );
    assert_eq!(
        (g.temperature, g.min_p, g.epsilon, g.beta),
        (1.0, 0.1, 0.2, 0.05)
    );
    assert_eq!(g.aggregation, Aggregation::Grpo);
    assert_eq!(
        GrpoConfig::preset(Preset::Paper, "detumbling", false).steps,
        3000
    );
    assert_eq!(
        GrpoConfig::preset(Preset::Paper, "van_der_pol", false).steps,
        500
    );
}

#[test]
fn toml_overrides_and_unknown_keys_are_rejected() {
    let dir = std::env::temp_dir().join(format!("llmctrl-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let good = dir.join("grpo.toml");
    std::fs::write(&good, "steps = 7\naggregation = \"dapo\"\nbeta = 0.0\n").unwrap();
    let g: GrpoConfig = load_toml(&good).unwrap();
    assert_eq!(
        (g.steps, g.aggregation, g.beta, g.group_size),
        (7, Aggregation::Dapo, 0.0, 8)
    );
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "stepz = 7\n").unwrap();
    let err = load_toml::<GrpoConfig>(&bad).unwrap_err().to_string();
    assert!(err.contains("stepz") && err.contains("bad.toml"), "{err}");
    assert!(validate_grpo(&GrpoConfig { group_size: 1, ..g }).is_err());
    std::fs::remove_dir_all(&dir).unwrap();
}
