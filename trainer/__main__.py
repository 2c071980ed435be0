"""`python -m trainer ...` (and `torchrun --nproc_per_node=N -m trainer ...`): same as tail-train."""
import sys

from trainer.cli import main

sys.exit(main())
