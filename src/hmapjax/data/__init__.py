"""Dataset readers and writers (BOP format)."""
