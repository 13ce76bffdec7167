"""Device drivers over the real bus interfaces (smbus2, spidev, UDP); no Zenoh inside.

Not yet built: the devices issue adds bno055, ads1263, mcp4728 and natnet.
"""
