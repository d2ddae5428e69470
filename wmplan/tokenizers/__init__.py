"""Tokenizers: FSQ quantization (`fsq`), and the image tokenizers built on it."""
