"""Helpers of the tests that are not tests: subprocess workers (fake devices, gloo processes) and process runners."""
