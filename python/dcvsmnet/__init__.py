"""DCVSMNet: the network on the dcvsm_ext ops (see python/dcvsmnet/model.py once it lands)."""
