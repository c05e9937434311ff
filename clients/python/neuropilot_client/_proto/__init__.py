"""Generated gRPC stubs of the neuropilot service (generate_stubs.py). Do not edit."""
