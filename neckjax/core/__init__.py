"""Bottom layer: errors, runtime switches (x64, compilation cache), atomic file writes, units, spatial
algebra, the store of compiled programs. Imports nothing of neckjax."""
