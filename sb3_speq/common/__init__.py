"""Building blocks shared by the SPEQ algorithm: fast kernels that do not depend on SB3."""
