"""The studies built on the library: they use its public API; no library module imports from here."""
