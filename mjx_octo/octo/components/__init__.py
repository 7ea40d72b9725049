"""Octo building blocks, one concept per file (tokenizers, block transformer, heads, ...)."""
