"""``python -m neuropilot_client.generate``: (re)generates the stubs from proto/."""

from neuropilot_client import generate

if __name__ == "__main__":
    print(generate(force=True))
