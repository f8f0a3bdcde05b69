import os
import sys

# The scripts live at the top level, one file per algorithm; tests import them as modules.
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
os.environ.setdefault("OMP_NUM_THREADS", "1")
