"""Point labels, label sets and dense masks: the readers every stage shares.

Class index = zero-based row order of the label set; 255 = unlabelled / ignore, everywhere.
"""

IGNORE = 255
