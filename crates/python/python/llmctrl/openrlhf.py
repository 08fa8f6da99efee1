"""llmctrl's reward and datasets for OpenRLHF.

OpenRLHF loads a custom reward from a Python file given as the remote reward URL
(``--remote_rm_url reward_func.py``; ``--reward.remote_url`` in its newer CLI) and calls its
``reward_func(queries, prompts, labels)``: ``queries`` are prompt + response, ``prompts`` the
prompts, ``labels`` the dataset's ``--label_key`` column. The file can be one line:

    from llmctrl.openrlhf import reward_func

A label is JSON text ``{"system": ..., "initial_state": [...]}`` (what :func:`dataset` writes),
or a bare start (a list or JSON list) with the system in ``$LLMCTRL_SYSTEM``. The curriculum
runs at ``$LLMCTRL_PROGRESS`` (default 1.0, the final weights): OpenRLHF passes no step.
Labels and queries are read by the Rust core (``llmctrl_eval::openrlhf``), the same code
``llmctrl serve-reward`` runs for ``--remote_rm_url http://HOST:PORT/get_reward``: the file and
the server give the same rewards for the same rows.

The result is OpenRLHF's dict: ``rewards`` (trained on), ``scores`` (for dynamic filtering;
the same values) and ``extra_logs`` (each component and ``parsed``, one value per row, as
OpenRLHF concatenates and splits them per sample), as torch tensors when torch is
importable, else as lists.
"""

import json
import os

from llmctrl import _batch, _native

__all__ = ["dataset", "reward_func"]

SYSTEM_ENV = "LLMCTRL_SYSTEM"


def _plain(label):
    # What the Rust core reads: JSON values (NumPy arrays and tensors as lists, bytes as text).
    if isinstance(label, (bytes, bytearray)):
        return label.decode("utf-8")
    if isinstance(label, dict):
        return {k: _plain(v) for k, v in label.items()}
    if hasattr(label, "tolist"):
        return label.tolist()
    return label


def _tensor(values):
    try:
        import torch
    except ImportError:
        return values
    return torch.tensor(values, dtype=torch.float32)


def reward_func(queries, prompts, labels, **kwargs):
    """The rewards of a batch, in OpenRLHF's ``{"rewards", "scores", "extra_logs"}``."""
    if not (len(queries) == len(prompts) == len(labels)):
        raise ValueError(
            f"queries, prompts and labels differ in length: {len(queries)}, {len(prompts)}, {len(labels)}"
        )
    out = _native.openrlhf_reward(
        list(queries),
        [p if isinstance(p, str) else None for p in prompts],
        [_plain(label) for label in labels],
        system=os.environ.get(SYSTEM_ENV) or None,
        progress=_batch.progress_from_env(),
    )
    return {
        "rewards": _tensor(out["rewards"]),
        "scores": _tensor(out["scores"]),
        "extra_logs": {k: _tensor(v) for k, v in out["extra_logs"].items()},
    }


def dataset(system, samples=2000, seed=0, split="train", chat=True):
    """One split of ``llmctrl data``'s records as OpenRLHF rows (``--input_key prompt
    --label_key label``, with ``--apply_chat_template`` when ``chat``): ``prompt`` (chat
    turns, or the plain text) and ``label`` (``{"system", "initial_state", "record_id"}`` as
    JSON text)."""
    rows = []
    for rec in _batch.records(system, samples, seed, split):
        label = {"system": str(system), "initial_state": rec["initial_state"], "record_id": rec["id"]}
        rows.append(
            {
                "prompt": _batch.chat_prompt(rec) if chat else _batch.plain_prompt(rec),
                "label": json.dumps(label),
            }
        )
    return rows
