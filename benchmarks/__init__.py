"""Speed and size measurements of meshwave and baseline codecs (not part of the library)."""
