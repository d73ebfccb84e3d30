"""MYO armband over BLE (bleak): protocol codec and the ``myo`` Emg backend."""
