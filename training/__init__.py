"""Training of learned bases. The decoders they produce live in btfcompress."""
