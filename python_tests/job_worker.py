"""What the job engine's tests run: a call that records its worker's pid,
then sleeps (a long task under way when the job is killed); and, run as a
script, a job of such calls on two workers whose supervisor is the process
the test kills."""

import dataclasses
import os
import pathlib
import sys
import time


@dataclasses.dataclass(frozen=True)
class Item:
    key: str
    folder: str


def sleeper(item: Item) -> None:
    (pathlib.Path(item.folder) / f"{item.key}.{os.getpid()}").write_text("")
    time.sleep(120)


if __name__ == "__main__":
    from pbrdf_mitsuba import jobs

    folder = sys.argv[1]
    jobs.run_calls(sleeper, [Item(f"t{k}", folder) for k in range(4)], workers=2)
