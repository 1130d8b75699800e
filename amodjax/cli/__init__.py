"""The command-line programs ``amodjax-train`` and ``amodjax-evaluate`` and their shared options."""
