"""In-process closed-loop harness and seeded evaluation of the needle-steering stack."""
