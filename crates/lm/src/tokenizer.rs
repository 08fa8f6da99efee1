//! Tokenizers: a HF `tokenizer.json`, a GGUF vocabulary, or a byte-level BPE trained here for
//! the built-in model. One wrapper type carries the ids generation needs (EOS, BOS) and the
//! chat template when the checkpoint has one.

use crate::error::{LmError, Result};
use std::path::Path;
use tokenizers::models::bpe::{BpeTrainerBuilder, BPE};
use tokenizers::models::TrainerWrapper;
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::pre_tokenizers::digits::Digits;
use tokenizers::pre_tokenizers::sequence::Sequence;
use tokenizers::pre_tokenizers::PreTokenizerWrapper;
use tokenizers::{AddedToken, ModelWrapper};

/// The end-of-sequence token of the built-in tokenizer.
pub const EOS_TOKEN: &str = "<|endoftext|>";
/// The padding token of the built-in tokenizer.
pub const PAD_TOKEN: &str = "<|pad|>";
/// The tags of the answer protocol (DESIGN.md §5); each is one token.
pub const TAG_TOKENS: [&str; 4] = ["<REASONING>", "</REASONING>", "<CONTROLS>", "</CONTROLS>"];

#[derive(Clone)]
pub struct Tokenizer {
    pub inner: tokenizers::Tokenizer,
    pub eos_ids: Vec<u32>,
    pub bos_id: Option<u32>,
    pub pad_id: Option<u32>,
    /// Jinja chat template from `tokenizer_config.json` or GGUF metadata, if any.
    pub chat_template: Option<String>,
}

fn tok_err(e: impl std::fmt::Display) -> LmError {
    LmError::Tokenizer(e.to_string())
}

impl Tokenizer {
    /// Wrap a `tokenizers::Tokenizer`; EOS is looked up among the usual end tokens.
    pub fn new(inner: tokenizers::Tokenizer) -> Self {
        let eos_ids = [
            "<|endoftext|>",
            "<|im_end|>",
            "</s>",
            "<|end_of_text|>",
            "<|eot_id|>",
        ]
        .iter()
        .filter_map(|t| inner.token_to_id(t))
        .take(1)
        .collect();
        let pad_id = inner.token_to_id(PAD_TOKEN);
        Tokenizer {
            inner,
            eos_ids,
            bos_id: None,
            pad_id,
            chat_template: None,
        }
    }

    pub fn from_file(path: &Path) -> Result<Self> {
        let inner = tokenizers::Tokenizer::from_file(path)
            .map_err(|e| LmError::Tokenizer(format!("{}: {e}", path.display())))?;
        Ok(Self::new(inner))
    }

    /// `tokenizer.json` of a HF directory; EOS/BOS from `tokenizer_config.json`, which also
    /// gives the chat template, and `config_eos`, the EOS ids of `config.json`.
    pub fn from_hf_dir(dir: &Path, config_eos: &[u32]) -> Result<Self> {
        let mut tok = Self::from_file(&dir.join("tokenizer.json"))?;
        let tc = dir.join("tokenizer_config.json");
        if let Ok(text) = std::fs::read_to_string(&tc) {
            let v: serde_json::Value =
                serde_json::from_str(&text).map_err(|source| LmError::Json {
                    path: tc.clone(),
                    source,
                })?;
            tok.chat_template = v
                .get("chat_template")
                .and_then(|c| c.as_str())
                .map(str::to_string);
            let named = |key: &str| {
                v.get(key)
                    .and_then(|t| {
                        t.as_str()
                            .or_else(|| t.get("content").and_then(|c| c.as_str()))
                    })
                    .and_then(|t| tok.inner.token_to_id(t))
            };
            if let Some(e) = named("eos_token") {
                tok.eos_ids = vec![e];
            }
            tok.bos_id = named("bos_token");
            if let Some(p) = named("pad_token") {
                tok.pad_id = Some(p);
            }
        }
        for &e in config_eos {
            if !tok.eos_ids.contains(&e) {
                tok.eos_ids.push(e);
            }
        }
        Ok(tok)
    }

    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        Ok(self
            .inner
            .encode(text, false)
            .map_err(tok_err)?
            .get_ids()
            .to_vec())
    }

    /// Decode keeping special tokens (the protocol tags must survive), except EOS/pad.
    pub fn decode(&self, ids: &[u32]) -> Result<String> {
        let ids: Vec<u32> = ids
            .iter()
            .copied()
            .filter(|i| !self.eos_ids.contains(i) && Some(*i) != self.pad_id)
            .collect();
        self.inner.decode(&ids, false).map_err(tok_err)
    }

    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    pub fn token_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }

    /// Write `tokenizer.json` (and a minimal `tokenizer_config.json`) into `dir`.
    pub fn save_hf(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| LmError::io(dir, e))?;
        self.inner
            .save(dir.join("tokenizer.json"), true)
            .map_err(tok_err)?;
        let name = |id: Option<u32>| id.and_then(|i| self.inner.id_to_token(i));
        let cfg = serde_json::json!({
            "tokenizer_class": "PreTrainedTokenizerFast",
            "eos_token": name(self.eos_ids.first().copied()),
            "pad_token": name(self.pad_id),
            "bos_token": name(self.bos_id),
            "chat_template": self.chat_template,
            "model_max_length": 1_000_000,
        });
        let p = dir.join("tokenizer_config.json");
        std::fs::write(&p, serde_json::to_string_pretty(&cfg).unwrap_or_default())
            .map_err(|e| LmError::io(&p, e))
    }
}

/// Train the built-in byte-level BPE on `corpus`: digits split one per token (so numbers are
/// read and written digit by digit), every byte representable, and the EOS, pad and protocol
/// tags as single special tokens with ids 0..6.
pub fn train_bpe<S: AsRef<str> + Send + Sync>(
    corpus: &[S],
    vocab_size: usize,
) -> Result<Tokenizer> {
    let mut specials = vec![
        AddedToken::from(EOS_TOKEN, true),
        AddedToken::from(PAD_TOKEN, true),
    ];
    specials.extend(TAG_TOKENS.iter().map(|t| AddedToken::from(*t, true)));
    let min_vocab = specials.len() + 256;
    if vocab_size < min_vocab {
        return Err(LmError::Tokenizer(format!(
            "vocab_size {vocab_size} is below {min_vocab} (256 bytes + special tokens)"
        )));
    }
    let trainer = BpeTrainerBuilder::new()
        .vocab_size(vocab_size)
        .min_frequency(2)
        .show_progress(false)
        .special_tokens(specials)
        .initial_alphabet(ByteLevel::alphabet().into_iter().collect())
        .build();
    let mut inner = tokenizers::Tokenizer::new(ModelWrapper::BPE(BPE::default()));
    inner.with_pre_tokenizer(Some(PreTokenizerWrapper::Sequence(Sequence::new(vec![
        PreTokenizerWrapper::Digits(Digits::new(true)),
        PreTokenizerWrapper::ByteLevel(ByteLevel::new(false, true, true)),
    ]))));
    inner.with_decoder(Some(tokenizers::DecoderWrapper::ByteLevel(
        ByteLevel::default(),
    )));
    let mut trainer = TrainerWrapper::BpeTrainer(trainer);
    inner
        .train(&mut trainer, corpus.iter().map(|s| s.as_ref()))
        .map_err(tok_err)?;
    let eos = inner
        .token_to_id(EOS_TOKEN)
        .ok_or_else(|| LmError::Tokenizer("trained tokenizer lost its EOS token".into()))?;
    let mut tok = Tokenizer::new(inner);
    tok.eos_ids = vec![eos];
    Ok(tok)
}

/// A byte-level BPE from a vocabulary and merges (GGUF `tokenizer.ggml.*`); `special` lists the
/// control tokens that must never be split; `split_digits` adds the one-digit pre-split that
/// SmolLM-style tokenizers use.
pub fn bpe_from_vocab(
    tokens: &[String],
    merges: &[String],
    special: &[u32],
    split_digits: bool,
) -> Result<Tokenizer> {
    let vocab: tokenizers::models::bpe::Vocab = tokens
        .iter()
        .enumerate()
        .map(|(i, t)| (t.clone(), i as u32))
        .collect();
    let merges: Vec<(String, String)> = merges
        .iter()
        .filter_map(|m| {
            let mut it = m.splitn(2, ' ');
            Some((it.next()?.to_string(), it.next()?.to_string()))
        })
        .collect();
    let bpe = BPE::builder()
        .vocab_and_merges(vocab, merges)
        .build()
        .map_err(tok_err)?;
    let mut inner = tokenizers::Tokenizer::new(ModelWrapper::BPE(bpe));
    let bl = PreTokenizerWrapper::ByteLevel(ByteLevel::new(false, true, true));
    if split_digits {
        inner.with_pre_tokenizer(Some(PreTokenizerWrapper::Sequence(Sequence::new(vec![
            PreTokenizerWrapper::Digits(Digits::new(true)),
            bl,
        ]))));
    } else {
        inner.with_pre_tokenizer(Some(bl));
    }
    inner.with_decoder(Some(tokenizers::DecoderWrapper::ByteLevel(
        ByteLevel::default(),
    )));
    let added: Vec<AddedToken> = special
        .iter()
        .filter_map(|&i| tokens.get(i as usize))
        .map(|t| AddedToken::from(t.clone(), true))
        .collect();
    inner.add_special_tokens(added).map_err(tok_err)?;
    Ok(Tokenizer::new(inner))
}

impl Tokenizer {
    /// The prompt for one user turn in the checkpoint's chat format. Only ChatML templates
    /// (`<|im_start|>`, used by Qwen and SmolLM) are rendered, without a Jinja engine; None for
    /// other templates or none.
    pub fn chat_prompt(&self, system: Option<&str>, user: &str) -> Option<String> {
        let t = self.chat_template.as_deref()?;
        if !t.contains("<|im_start|>") {
            return None;
        }
        let mut s = String::new();
        if let Some(sys) = system {
            s.push_str(&format!("<|im_start|>system\n{sys}<|im_end|>\n"));
        }
        s.push_str(&format!(
            "<|im_start|>user\n{user}<|im_end|>\n<|im_start|>assistant\n"
        ));
        Some(s)
    }
}
