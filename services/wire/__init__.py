"""wire: the two draw-wire sensors on an ADS1263 -> wire/sample (services.wire.service)."""
