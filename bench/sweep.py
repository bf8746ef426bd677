"""What ends a bench's batch sweep normally, one definition for the JAX and the PyTorch benches."""

from __future__ import annotations


def is_out_of_memory(error: Exception | str) -> bool:
    """An allocation failure, from its exception or message: XLA's (at compile or at run time) or PyTorch's. It marks
    the largest batch that fits; any other failure is one the bench must report."""
    text = str(error)
    return "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower()
