"""fusion: the REKF and its peers -> state/estimate. Not yet built (estimation issue)."""
