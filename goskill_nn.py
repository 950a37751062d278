"""The causal transformer shared by the models: the skill decoder (extract_skills.SkillModel, Eq. 7), the
policy (train_policy.SeqPolicy, Eq. 8) and MTDiff-P's denoiser. A GPT-2-style block, as the authors' code
(both of its transformers are HF GPT-2); the paper's models are built on it in the stage files."""

from __future__ import annotations

import contextlib

import torch
import torch.nn as nn
import torch.nn.functional as F


class Block(nn.Module):
    """Pre-LayerNorm transformer block with causal self-attention (nanoGPT style, ReLU MLP: Table 4)."""

    def __init__(self, d_model: int, n_heads: int, dropout: float):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(d_model), nn.LayerNorm(d_model)
        self.qkv, self.proj = nn.Linear(d_model, 3 * d_model), nn.Linear(d_model, d_model)
        self.mlp = nn.Sequential(
            nn.Linear(d_model, 4 * d_model), nn.ReLU(), nn.Linear(4 * d_model, d_model), nn.Dropout(dropout)
        )
        self.n_heads, self.dropout = n_heads, dropout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, L, C = x.shape
        q, k, v = (
            self.qkv(self.ln1(x)).view(B, L, 3, self.n_heads, C // self.n_heads).permute(2, 0, 3, 1, 4)
        )  # 3 x [B, h, L, C/h]
        # CPU attention in fp32 even under autocast: its bf16 backward is ~9x slower than fp32 here (profiled)
        on_cpu = x.device.type == "cpu"
        with torch.autocast("cpu", enabled=False) if on_cpu else contextlib.nullcontext():
            if on_cpu and q.dtype in (torch.bfloat16, torch.float16):
                q, k, v = q.float(), k.float(), v.float()
            y = F.scaled_dot_product_attention(
                q, k, v, is_causal=True, dropout_p=self.dropout if self.training else 0.0
            )
        x = x + F.dropout(self.proj(y.transpose(1, 2).reshape(B, L, C)), self.dropout, self.training)
        return x + self.mlp(self.ln2(x))


class CausalTransformer(nn.Module):
    """Token embeddings [B, L, d] -> causal features [B, L, d]; used by the decoder and the policy.

    positions: add a learned position embedding per token (off for the official decoder, which embeds the
    window step instead). init "gpt2": the blocks' Linear weights N(0, 0.02), biases 0 (HF GPT-2's
    `_init_weights`, which the official code builds on); "torch": PyTorch's defaults.
    """

    def __init__(
        self,
        n_layers: int,
        n_heads: int,
        d_model: int,
        dropout: float,
        max_len: int,
        positions: bool = True,
        init: str = "torch",
    ):
        super().__init__()
        self.pos = nn.Parameter(torch.zeros(1, max_len, d_model)) if positions else None
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList(Block(d_model, n_heads, dropout) for _ in range(n_layers))
        self.ln_f = nn.LayerNorm(d_model)
        if init == "gpt2":
            for m in self.blocks.modules():
                if isinstance(m, nn.Linear):
                    nn.init.normal_(m.weight, 0.0, 0.02)
                    nn.init.zeros_(m.bias)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        x = self.drop(tokens if self.pos is None else tokens + self.pos[:, : tokens.shape[1]])
        for block in self.blocks:
            x = block(x)
        return self.ln_f(x)
