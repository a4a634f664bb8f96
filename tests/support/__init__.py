"""Helpers the tests share: loopback Zenoh peers and processes, fakes, certificates."""
