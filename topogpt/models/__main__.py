"""`python -m topogpt.models`: the presets' parameter counts next to the paper's."""

from topogpt.models import print_parameter_counts

print_parameter_counts()
