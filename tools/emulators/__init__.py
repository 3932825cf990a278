"""Hardware emulators that speak the ICD: frame/word encoders (frames.py, here) and the live
ADC1 node and TCM2 device on top of them (adc1_node.py, tcm2_device.py)."""
