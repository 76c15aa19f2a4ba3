"""The encoder state's format name and version, in a module that imports nothing.

The identity dictionary checks the encoder state it carries against these without loading the
encoder itself: importing `keyregion.encoders` loads torch, which `kr-dict validate` has no use for.
"""

ENCODER_FORMAT = "keyregion-omni-modeler"
ENCODER_VERSION = 2           # written: the fitted matrices as float32 array blocks
ENCODER_VERSIONS = (1, 2)     # read (1: the matrices as lists of numbers)
ENCODER_VERSIONS_TEXT = " or ".join(map(str, ENCODER_VERSIONS))
