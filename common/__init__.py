"""Helpers every package uses, below models/, datasets/, evaluation/, matching/ and training/:
fingerprints, files written whole (atomic_files), Ctrl-C and SIGTERM handling (interrupt)."""
