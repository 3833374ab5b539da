"""Files in and out, in one place: atomic writes and the bounded readers of files made by others
(JSON, ``.npy``/``.npz`` in :mod:`.files`; the pickle opcode walker in :mod:`.pickle_data`)."""
