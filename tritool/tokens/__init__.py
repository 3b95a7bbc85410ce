"""Triplane tokens for downstream policies: budgets, patchify, export, and a PyTorch loader.

`from tritool.tokens import TokenDataset, TriplaneTokenizer` (see tokens/reader.py, tokens/patchify.py).
"""

from tritool.tokens.budget import token_budget
from tritool.tokens.patchify import TokenLayout, TriplaneTokenizer, patchify_triplane, unpatchify_plane


def __getattr__(name):  # the dataset pulls in pyarrow readers; import on first use
    if name == "TokenDataset":
        from tritool.tokens.reader import TokenDataset

        return TokenDataset
    raise AttributeError(name)


__all__ = ["TokenDataset", "TokenLayout", "TriplaneTokenizer", "patchify_triplane", "token_budget", "unpatchify_plane"]
