"""The ModAttn network: modality encoders, one attention block + register slot per module, decoders.

Tokens (keys/values) of the attention layers, in this order:
``[image patches (Gh*Gw) | language (1) | proprioception (1) | register slots (one per module)]``.
Register slots are the queries. Layer ``l`` runs the blocks of the modules the spec hosts in layer
``l``; each reads all tokens (including the slots written by earlier layers) and writes its own slot.
A module's query is its slot plus the tokens of its declared non-image inputs (parent slots,
language, proprio), so where it looks can depend on what its parents found (TAR2D looks for the
object LANG picked). A slot keeps its value after its layer, so it "stores the output of a module"
(paper, App.). Each
module owns its query/key/value projections, feed-forward and decoder, so a module can be frozen,
re-initialised or transferred on its own.

A module named in ``class_readers`` sees the classifier modules of earlier layers (those with an
integer target: LANG) through their decoded class only: in its query (where it declares them as
inputs) and among its keys / values, a classifier's slot is replaced by `ClassEmbedding` of the
classifier's class probabilities. Every other module, and the classifier's own decoder, read the
slot the classifier's block wrote. With ``class_readers_see_language`` false a reader attends only to
the image patches, proprioception, its own slot and the slots of its declared inputs: the language
token and the other slots (which may carry the sentence) are masked out, so where its inputs are
classifiers or other readers (TAR2D reads LANG, TAR3D reads TAR2D) it sees the instruction only
through the decoded class.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from modattn_data.contract import ACTION
from modattn_data.hierarchy import HierarchySpec

from .configuration_modattn import ModAttnConfig


def mlp(d_in: int, hidden: list[int], d_out: int, dropout: float = 0.0) -> nn.Sequential:
    layers: list[nn.Module] = []
    d = d_in
    for h in hidden:
        layers += [nn.Linear(d, h), nn.GELU()]
        if dropout > 0:
            layers.append(nn.Dropout(dropout))
        d = h
    layers.append(nn.Linear(d, d_out))
    return nn.Sequential(*layers)


def _norm(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, c), c)


class ResBlock(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(c, c, 3, 1, 1, bias=False), _norm(c), nn.ReLU(inplace=True),
            nn.Conv2d(c, c, 3, 1, 1, bias=False), _norm(c),
        )

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(x + self.body(x))


class ImageEncoder(nn.Module):
    """CNN (paper Tab. image encoder for the `paper` preset) -> (B, Gh*Gw, D) tokens + 2-D positions.

    Positions: ``fourier`` (default) adds a learned projection of each patch centre's normalised
    (u, v) and their sin/cos at ``position_frequencies`` octaves. Because the raw (u, v) are among the
    features, an attention-weighted mean of patch values carries the attended image position (a soft
    argmax), which is what lets TAR3D / EE3D read a precise location from a 2-D module's slot and
    generalise to layouts never seen in training. ``learned`` is one free embedding per row and column.
    """

    def __init__(self, cfg: ModAttnConfig):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for k, c, s in zip(cfg.cnn_kernels, cfg.cnn_channels, cfg.cnn_strides, strict=True):
            layers += [nn.Conv2d(c_in, c, k, s, k // 2, bias=False), _norm(c), nn.ReLU(inplace=True)]
            c_in = c
        layers += [ResBlock(c_in) for _ in range(cfg.cnn_res_blocks)]
        layers.append(nn.Conv2d(c_in, cfg.dim_model, 1))
        self.cnn = nn.Sequential(*layers)
        g = cfg.grid_size
        self.grid = g
        self.position_encoding = cfg.position_encoding
        if cfg.position_encoding == "learned":
            self.pos_row = nn.Parameter(torch.randn(g, cfg.dim_model) * 0.02)
            self.pos_col = nn.Parameter(torch.randn(g, cfg.dim_model) * 0.02)
        else:
            self.register_buffer("pos_features", fourier_grid(g, cfg.position_frequencies), persistent=False)
            self.pos_proj = nn.Linear(self.pos_features.shape[-1], cfg.dim_model)

    def forward(self, img: Tensor) -> Tensor:
        x = self.cnn(img)  # (B, D, Gh, Gw)
        b, d, gh, gw = x.shape
        if (gh, gw) != (self.grid, self.grid):
            raise ValueError(f"image gives a {gh}x{gw} grid; this encoder was built for {self.grid}x{self.grid}")
        x = x.flatten(2).transpose(1, 2)  # (B, Gh*Gw, D), row-major: token = row * Gw + col
        if self.position_encoding == "learned":
            pos = (self.pos_row[:, None, :] + self.pos_col[None, :, :]).reshape(gh * gw, d)
        else:
            pos = self.pos_proj(self.pos_features)
        return x + pos


def fourier_grid(g: int, frequencies: int) -> Tensor:
    """(g*g, 2 + 4*frequencies) features of the patch centres, row-major: (u, v) in [-1, 1] and
    sin/cos(2^k * pi * u), sin/cos(2^k * pi * v) for k < frequencies."""
    c = (torch.arange(g, dtype=torch.float32) + 0.5) / g * 2 - 1
    v, u = torch.meshgrid(c, c, indexing="ij")  # v: row, u: column
    uv = torch.stack([u, v], -1).reshape(g * g, 2)
    feats = [uv]
    for k in range(frequencies):
        feats += [torch.sin((2**k) * math.pi * uv), torch.cos((2**k) * math.pi * uv)]
    return torch.cat(feats, -1)


class ModuleBlock(nn.Module):
    """One module: its slot (the query) attends over all tokens; residual + feed-forward."""

    def __init__(self, dim: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.o = nn.Linear(dim, dim)
        self.ff = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, ff), nn.GELU(), nn.Linear(ff, dim))
        self.drop = nn.Dropout(dropout)

    def forward(self, slot: Tensor, tokens: Tensor, hidden: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """slot (B, D), tokens (B, N, D) -> new slot (B, D), attention map (B, H, N) (softmax over N);
        hidden (N,) bool, optional: keys the slot may not attend to (their attention is 0)."""
        b, n, d = tokens.shape
        h, dh = self.heads, d // self.heads
        q = self.q(self.norm_q(slot)).view(b, h, 1, dh)
        kv = self.norm_kv(tokens)
        k = self.k(kv).view(b, n, h, dh).transpose(1, 2)  # (B, H, N, dh)
        v = self.v(kv).view(b, n, h, dh).transpose(1, 2)
        logits = (q @ k.transpose(-1, -2)) / math.sqrt(dh)  # (B, H, 1, N)
        if hidden is not None:
            logits = logits.masked_fill(hidden, float("-inf"))
        attn = torch.softmax(logits, dim=-1)
        out = (attn @ v).reshape(b, d)
        slot = slot + self.drop(self.o(out))
        slot = slot + self.drop(self.ff(slot))
        return slot, attn.squeeze(2)


class ClassEmbedding(nn.Module):
    """A classifier module's decoded class, as the ``class_readers`` read it: logits (B, C) -> (B, D),
    the softmax-weighted mean of one learned vector per class (``weight`` (D, C)).

    A column starts as the mean slot of its class over the first training frames that show the class
    (`init_from`, like a codebook initialised from data), so a checkpoint fine-tuned with
    ``class_readers`` starts near the vectors those modules read before. ``ready`` (C,) marks the
    initialised columns; it is saved with the checkpoint."""

    def __init__(self, n_classes: int, dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(dim, n_classes) * 0.02)
        self.register_buffer("ready", torch.zeros(n_classes, dtype=torch.bool))

    @property
    def complete(self) -> bool:
        return bool(self.ready.all())

    @torch.no_grad()
    def init_from(self, slot: Tensor, labels: Tensor) -> None:
        """slot (B, D) the module's own slot; labels (B,) its class labels (< 0: unknown, skipped)."""
        for k in labels[(labels >= 0) & (labels < self.ready.numel())].unique().tolist():
            if not self.ready[k]:
                self.weight[:, k] = slot[labels == k].mean(0).to(self.weight.dtype)
                self.ready[k] = True

    def forward(self, logits: Tensor) -> Tensor:
        return logits.softmax(-1).to(self.weight.dtype) @ self.weight.t()


class ModAttnNet(nn.Module):
    """Encoders, one `ModuleBlock` + register slot + decoder per module of the spec.

    Decoders: ``action`` target -> MLP to ``chunk_size * action_dim`` (the controller); an integer
    target (``class_targets``) -> ``n_classes`` logits; any other target -> ``label_dims[target]``
    values; a module without a target has no decoder (its slot only feeds later modules).
    """

    def __init__(
        self,
        cfg: ModAttnConfig,
        spec: HierarchySpec,
        state_dim: int,
        action_dim: int,
        text_dim: int,
        n_classes: int,
        label_dims: dict[str, int],
        class_targets: list[str],
    ):
        super().__init__()
        d = cfg.dim_model
        self.spec = spec
        self.names = spec.module_names
        self.chunk_size = cfg.chunk_size
        self.action_dim = action_dim
        self.vision = ImageEncoder(cfg)
        self.text_proj = nn.Linear(text_dim, d)
        self.proprio = mlp(state_dim, list(cfg.proprio_hidden), d)
        # state history (B, H * state_dim) -> added to the proprioception token; the last layer starts
        # at zero, so a checkpoint without history keeps its behaviour when history is added
        self.history = None
        if cfg.state_history:
            self.history = mlp(len(cfg.state_history) * state_dim, list(cfg.proprio_hidden), d)
            nn.init.zeros_(self.history[-1].weight)
            nn.init.zeros_(self.history[-1].bias)
        self.slots = nn.ParameterDict({m: nn.Parameter(torch.randn(d) * 0.02) for m in self.names})
        self.blocks = nn.ModuleDict(
            {m: ModuleBlock(d, cfg.n_heads, cfg.dim_feedforward, cfg.dropout) for m in self.names}
        )
        dec: dict[str, nn.Module] = {}
        for m in spec.modules:
            if m.target is None:
                continue
            if m.target == ACTION:
                dec[m.name] = mlp(d, list(cfg.controller_hidden), cfg.chunk_size * action_dim, cfg.dropout)
            elif m.target in class_targets:
                dec[m.name] = mlp(d, [cfg.decoder_hidden], n_classes)
            else:
                dec[m.name] = mlp(d, [cfg.decoder_hidden], label_dims[m.target])
        self.decoders = nn.ModuleDict(dec)
        # class_readers: {reader: the classifiers of earlier layers, which it reads as their decoded
        # class} and one ClassEmbedding per classifier read so
        classifiers = [m.name for m in spec.modules if m.target in class_targets]
        self.class_reads = {r: [c for c in classifiers if spec.layer_of(c) < spec.layer_of(r)] for r in cfg.class_readers}
        self.class_embed = nn.ModuleDict(
            {c: ClassEmbedding(n_classes, d) for c in self.names if any(c in v for v in self.class_reads.values())}
        )
        self.layers = [
            [m for m in self.names if spec.layer_of(m) == layer] for layer in range(spec.num_layers)
        ]
        self.num_image_tokens = cfg.grid_size**2
        # class_readers_see_language=false: (M, N) the keys each reader may not attend to (row: module in
        # spec order; all False for the other modules) — the sentence's token and the slots of the
        # modules it does not declare as inputs, which may carry the sentence
        hidden = None
        if not cfg.class_readers_see_language:
            hidden = torch.zeros(len(self.names), self.num_image_tokens + 2 + len(self.names), dtype=torch.bool)
            for r in self.class_reads:
                row = hidden[self.names.index(r)]
                row[self.token_index("language")] = True
                for n in self.names:
                    if n != r and n not in spec.module(r).inputs:
                        row[self.token_index(n)] = True
        self.register_buffer("reader_hidden", hidden, persistent=False)

    def token_index(self, name: str) -> int:
        """Index of a non-image key token: 'language', 'proprio' or a module's register slot."""
        z = self.num_image_tokens
        if name == "language":
            return z
        if name == "proprio":
            return z + 1
        return z + 2 + self.names.index(name)

    def replace_proprio(self, state_dim: int, hidden: list[int]) -> None:
        d = self.text_proj.out_features
        self.proprio = mlp(state_dim, hidden, d).to(self.text_proj.weight.device)

    @property
    def class_embeddings_incomplete(self) -> bool:
        """Whether some `ClassEmbedding` column still waits for its first training frames."""
        return any(not e.complete for e in self.class_embed.values())

    def forward(
        self, image: Tensor, lang: Tensor, state: Tensor, history: Tensor | None = None,
        class_labels: dict[str, Tensor] | None = None,
    ) -> dict:
        """image (B, 3, S, S) normalised, S = image_size; lang (B, text_dim) the instruction's
        sentence embedding; state (B, state_dim) normalised joints; history (B, H * state_dim) the
        state's differences to its past (`state_history.history_features`), with ``state_history``
        only; class_labels {classifier: (B,)} the class labels of the classifiers that
        ``class_readers`` read, which initialise their `ClassEmbedding` columns not yet set
        (training). Returns

        * ``slots``: {module: (B, D)} each module's register slot after its layer;
        * ``classes``: {classifier: (B, D)} the `ClassEmbedding` of the classifiers the
          ``class_readers`` read (what those read in the classifier's place);
        * ``attn``: {module: (B, heads, N)} its attention over the N = G*G + 2 + M key tokens
          ``[patches (row-major) | language | proprio | slots (spec order)]``;
        * ``outputs``: {module: (B, out)} its decoded slot (modules with a target only).
        """
        img_tok = self.vision(image)  # (B, G*G, D)
        b = img_tok.shape[0]
        lang_tok = self.text_proj(lang.to(img_tok.dtype))[:, None]  # (B, 1, D)
        prop_tok = self.proprio(state)[:, None]  # (B, 1, D)
        if self.history is not None:
            if history is None:
                raise ValueError("this network encodes a state history: pass history (B, H * state_dim)")
            prop_tok = prop_tok + self.history(history.to(prop_tok.dtype))[:, None]
        slots = {m: self.slots[m].expand(b, -1) for m in self.names}  # learned initial slots, (B, D) each
        attn: dict[str, Tensor] = {}
        outputs: dict[str, Tensor] = {}
        named = {"language": lang_tok[:, 0], "proprio": prop_tok[:, 0]}
        classes: dict[str, Tensor] = {}
        for hosted in self.layers:
            # keys / values of this layer: (B, N, D); the slots as the earlier layers left them
            tokens = torch.cat([img_tok, lang_tok, prop_tok, torch.stack([slots[m] for m in self.names], 1)], 1)
            new = {}
            for m in hosted:
                # the query is conditioned on the module's declared non-image inputs (its parents'
                # slots, language, proprio): without this a slot's query is a constant and e.g. TAR2D
                # could not look for the object that LANG picked
                seen = {**slots, **{c: classes[c] for c in self.class_reads[m]}} if m in self.class_reads else slots
                query = slots[m]
                for inp in self.spec.module(m).inputs:
                    src = named.get(inp, seen.get(inp))
                    if src is not None and inp not in (m,):
                        query = query + src
                keys, hidden = tokens, None
                if m in self.class_reads:  # the classifiers' slots replaced by their decoded class
                    keys = torch.cat([tokens[:, : self.token_index(self.names[0])],
                                      torch.stack([seen[n] for n in self.names], 1)], 1)
                    hidden = None if self.reader_hidden is None else self.reader_hidden[self.names.index(m)]
                new[m], attn[m] = self.blocks[m](query, keys, hidden)
            slots.update(new)
            for c in hosted:
                if c in self.class_embed:
                    outputs[c] = self.decoders[c](slots[c])
                    if class_labels is not None and c in class_labels:
                        self.class_embed[c].init_from(slots[c], class_labels[c].reshape(-1))
                    classes[c] = self.class_embed[c](outputs[c])
        outputs.update({m: dec(slots[m]) for m, dec in self.decoders.items() if m not in outputs})
        return {"slots": slots, "classes": classes, "attn": attn, "outputs": outputs}
