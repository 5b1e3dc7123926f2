"""Run logging: a plain-text log file, TensorBoard scalars and a JSON-lines history in the run folder."""

from __future__ import annotations

import json
import time
from pathlib import Path


class RunLogger:
    """Writes ``train.log`` (text), ``history.jsonl`` (one record per logged step/epoch) and
    TensorBoard scalars under ``<run>/tb``. Only the main rank should create one."""

    def __init__(self, run_dir: Path, tensorboard: bool = True):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._text = open(self.run_dir / "train.log", "a", buffering=1)
        self._history = open(self.run_dir / "history.jsonl", "a", buffering=1)
        self._tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(self.run_dir / "tb"))
            except Exception as exc:  # tensorboard missing: keep the text logs
                hint = '; pip install "oaaformer[train]" installs it' if isinstance(exc, ImportError) else ""
                self.info(f"TensorBoard disabled ({exc.__class__.__name__}: {exc}){hint}")

    def drop_history_after(self, step: int, epoch: int) -> int:
        """Resuming at ``step`` (``epoch``): remove the records a run wrote after its last saved
        step (it runs those steps again), i.e. train records of steps > ``step``, validation
        records of epochs >= ``epoch``, and a line cut short by a kill. Returns how many went."""
        path = self.run_dir / "history.jsonl"
        self._history.close()
        kept, dropped = [], 0
        for line in path.read_text().splitlines() if path.is_file() else []:
            try:
                record = json.loads(line)
                late = int(record.get("step", 0)) > step or (
                    record.get("tag") == "val" and int(record.get("epoch", -1)) >= epoch
                )
            except (ValueError, TypeError, AttributeError):
                late = True
            if late:
                dropped += 1
            else:
                kept.append(line)
        if dropped:
            from ..io.atomic import atomic_write

            with atomic_write(path, "w") as fh:
                fh.write("".join(line + "\n" for line in kept))
        self._history = open(path, "a", buffering=1)
        return dropped

    def info(self, message: str) -> None:
        self._text.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {message}\n")

    def scalars(self, tag: str, values: dict[str, float], step: int, extra: dict | None = None) -> None:
        record = {"tag": tag, "step": int(step), **{k: float(v) for k, v in values.items()}}
        if extra:
            record.update(extra)
        self._history.write(json.dumps(record) + "\n")
        if self._tb is not None:
            for key, value in values.items():
                self._tb.add_scalar(f"{tag}/{key}", float(value), int(step))

    def close(self) -> None:
        if self._tb is not None:
            self._tb.flush()
            self._tb.close()
        self._text.close()
        self._history.close()
