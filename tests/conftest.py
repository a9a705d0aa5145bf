"""Test-wide setup. Its presence puts tests/ on sys.path (pytest's default "prepend"
import mode), so every test directory imports the shared fakes as ``import fakes``."""
