"""Design phase (paper section 4.2): the direct feature mapping and, later, the classifier."""
