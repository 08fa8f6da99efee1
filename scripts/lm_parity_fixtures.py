#!/usr/bin/env python3
"""Parity fixtures for crates/lm: tiny random Qwen3, Qwen2 and Llama checkpoints written with
Hugging Face transformers, with their logits on fixed inputs, their greedy continuations and a
PEFT LoRA adapter with its logits. Run by hand (not by CI):

    python3 -m venv /tmp/hf && /tmp/hf/bin/pip install torch transformers peft safetensors
    /tmp/hf/bin/python scripts/lm_parity_fixtures.py crates/lm/tests/fixtures

Every model is f32 with eager attention so the reference is the plain mathematics.
"""
import json
import os
import sys

import torch
from safetensors.torch import save_file
from transformers import (LlamaConfig, LlamaForCausalLM, Qwen2Config, Qwen2ForCausalLM,
                          Qwen3Config, Qwen3ForCausalLM)

OUT = sys.argv[1] if len(sys.argv) > 1 else "crates/lm/tests/fixtures"
VOCAB = 96
COMMON = dict(vocab_size=VOCAB, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
              num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=128,
              rms_norm_eps=1e-6, initializer_range=0.2, eos_token_id=2, bos_token_id=1,
              pad_token_id=0)
# Right-padded batch: row 1 has two padding tokens at the end.
INPUT_IDS = [[5, 17, 42, 8, 77, 3, 64, 23, 11], [9, 31, 2, 56, 70, 14, 88, 0, 0]]
MASK = [[1] * 9, [1] * 7 + [0, 0]]
PROMPT = [[4, 19, 60, 33, 7]]
NEW_TOKENS = 12


def perturb_norms(model, gen):
    # Random norm weights and biases, so the test sees every parameter (init sets them to 1/0).
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("norm.weight"):
                p.copy_(1.0 + 0.2 * torch.randn(p.shape, generator=gen))
            elif name.endswith(".bias"):
                p.copy_(0.1 * torch.randn(p.shape, generator=gen))


def write(name, model):
    d = os.path.join(OUT, name)
    os.makedirs(d, exist_ok=True)
    model.save_pretrained(d, safe_serialization=True)
    ids = torch.tensor(INPUT_IDS)
    mask = torch.tensor(MASK)
    with torch.no_grad():
        logits = model(input_ids=ids, attention_mask=mask).logits
        gen = model.generate(torch.tensor(PROMPT), max_new_tokens=NEW_TOKENS, do_sample=False,
                             eos_token_id=None, pad_token_id=0)
    save_file({"input_ids": ids.to(torch.int64), "attention_mask": mask.to(torch.int64),
               "logits": logits.contiguous(), "prompt": torch.tensor(PROMPT),
               "greedy": gen[:, len(PROMPT[0]):].contiguous()},
              os.path.join(d, "expected.safetensors"))
    return d


def main():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    rope = {"rope_type": "default", "rope_theta": 10000.0}

    qwen3 = Qwen3ForCausalLM(Qwen3Config(**COMMON, head_dim=8, tie_word_embeddings=True,
                                         rope_parameters=rope, attn_implementation="eager"))
    perturb_norms(qwen3, gen)
    qwen3.eval()
    qdir = write("qwen3", qwen3)

    qwen2 = Qwen2ForCausalLM(Qwen2Config(**COMMON, tie_word_embeddings=False,
                                         rope_parameters={"rope_type": "default",
                                                          "rope_theta": 50000.0},
                                         attn_implementation="eager"))
    perturb_norms(qwen2, gen)
    qwen2.eval()
    write("qwen2", qwen2)

    llama = LlamaForCausalLM(LlamaConfig(**COMMON, tie_word_embeddings=False,
                                         rope_parameters={"rope_type": "default",
                                                          "rope_theta": 100000.0},
                                         attn_implementation="eager"))
    perturb_norms(llama, gen)
    llama.eval()
    write("llama", llama)

    # A PEFT adapter in PEFT's own layout, with B non-zero so it changes the logits.
    from peft import LoraConfig, get_peft_model
    peft_model = get_peft_model(qwen3, LoraConfig(r=4, lora_alpha=8, lora_dropout=0.0,
                                                  target_modules=["q_proj", "v_proj", "down_proj"],
                                                  task_type="CAUSAL_LM"))
    with torch.no_grad():
        for name, p in peft_model.named_parameters():
            if "lora_B" in name:
                p.copy_(0.3 * torch.randn(p.shape, generator=gen))
    peft_model.eval()
    adir = os.path.join(OUT, "qwen3_peft_adapter")
    peft_model.save_pretrained(adir)
    with torch.no_grad():
        logits = peft_model(input_ids=torch.tensor(INPUT_IDS),
                            attention_mask=torch.tensor(MASK)).logits
    save_file({"logits": logits.contiguous()}, os.path.join(adir, "expected.safetensors"))
    print(json.dumps({"written": [qdir, adir]}))


if __name__ == "__main__":
    main()
