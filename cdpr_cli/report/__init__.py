"""Report layer: tables, figures and output writers (the only place matplotlib is imported)."""
