"""wire: the ADS1263 draw-wire sensors -> wire/sample. Not yet built (devices issue)."""
