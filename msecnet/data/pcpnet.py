"""The PCPNet data layout (clouds in one folder, split lists in `list/` or beside them) and the
download of the official `pclouds.zip` with progress, resume and integrity checks."""
import os
import shutil
import urllib.error
import urllib.request
import zipfile

from ..utils import file_sha256, progress

PCPNET_PAGE = "http://geometry.cs.ucl.ac.uk/projects/2018/pcpnet/"
PCPNET_URL = PCPNET_PAGE + "pclouds.zip"
LIST_DIRS = ("list", ".")


def list_path(data_dir, name):
    """Where list `name` (with or without .txt, or a path) lives for a PCPNet-layout data_dir."""
    if os.path.isfile(name):
        return name
    fname = name if name.endswith(".txt") else name + ".txt"
    for sub in LIST_DIRS:
        path = os.path.join(data_dir, sub, fname)
        if os.path.isfile(path):
            return path
    raise FileNotFoundError(f"list {name!r} not found in {data_dir}/list/ or {data_dir}/")


def available_lists(data_dir):
    """{list name: path} of every .txt list in data_dir/list/ and data_dir/."""
    found = {}
    for sub in LIST_DIRS:
        folder = os.path.join(data_dir, sub)
        if os.path.isdir(folder):
            for f in sorted(os.listdir(folder)):
                if f.endswith(".txt") and f[:-4] not in found:
                    found[f[:-4]] = os.path.join(folder, f)
    return found


# ------------------------------------------------------------------------------------- download
class DownloadError(RuntimeError):
    pass


def _offline_message(url, why):
    return (f"could not download {url} ({why}). Get pclouds.zip from {PCPNET_PAGE} on a machine with "
            "network access and run `msecnet data download-pcpnet DIR --zip PATH/pclouds.zip` to unpack it")


def download(url, dest, timeout=20.0, show_progress=True, chunk=1 << 20):
    """Download url to dest, resuming a previous partial download (`dest.part`) with an HTTP Range
    request; the file only appears at dest once complete and of the announced size."""
    part = dest + ".part"
    have = os.path.getsize(part) if os.path.isfile(part) else 0
    request = urllib.request.Request(url, headers={"Range": f"bytes={have}-"} if have else {})
    try:
        response = urllib.request.urlopen(request, timeout=timeout)
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and have:  # the part file already holds everything
            os.replace(part, dest)
            return dest
        raise DownloadError(_offline_message(url, f"HTTP {exc.code}")) from None
    except (urllib.error.URLError, OSError) as exc:
        raise DownloadError(_offline_message(url, getattr(exc, "reason", exc))) from None
    with response:
        resumed = response.status == 206
        if not resumed:
            have = 0
        length = response.headers.get("Content-Length")
        total = have + int(length) if length is not None else None
        bar = progress(total=total, desc="pclouds.zip", unit="B", disable=None if show_progress else True)
        bar.update(have)
        with open(part, "ab" if resumed else "wb") as f:
            while True:
                try:
                    block = response.read(chunk)
                except OSError as exc:
                    raise DownloadError(f"the download of {url} broke off ({exc}); run the command again "
                                        "to resume it") from None
                if not block:
                    break
                f.write(block)
                bar.update(len(block))
        bar.close()
    size = os.path.getsize(part)
    if total is not None and size != total:
        raise DownloadError(f"the download of {url} stopped at {size} of {total} bytes; run the command "
                            "again to resume it")
    os.replace(part, dest)
    return dest


def check_zip(path, sha256=None):
    """Integrity: an optional expected sha256, then every member's CRC."""
    if sha256 and file_sha256(path).lower() != sha256.lower():
        raise DownloadError(f"{path}: sha256 does not match the expected {sha256}; delete it and download again")
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except zipfile.BadZipFile:
        raise DownloadError(f"{path} is not a valid zip file (truncated or not pclouds.zip); delete it and "
                            "download again") from None
    if bad is not None:
        raise DownloadError(f"{path}: member {bad} fails its CRC check; delete the file and download again")


def unpack(zip_path, data_dir):
    """Unpack pclouds.zip into data_dir: clouds at the top, list files (*.txt) in data_dir/list/.
    A single top-level folder in the zip is stripped; members escaping data_dir are refused."""
    os.makedirs(os.path.join(data_dir, "list"), exist_ok=True)
    root = os.path.realpath(data_dir)
    with zipfile.ZipFile(zip_path) as z:
        files = [m for m in z.infolist() if not m.is_dir()]
        tops = {m.filename.split("/", 1)[0] for m in files}
        strip = len(tops) == 1 and all("/" in m.filename for m in files)
        names = []
        for m in progress(files, desc="unpacking", unit="file"):
            rel = m.filename.split("/", 1)[1] if strip else m.filename
            base = os.path.basename(rel)
            target = os.path.join(data_dir, "list", base) if base.endswith(".txt") else os.path.join(data_dir, rel)
            if not os.path.realpath(target).startswith(root + os.sep):
                raise DownloadError(f"{zip_path}: member {m.filename!r} would be written outside {data_dir}")
            os.makedirs(os.path.dirname(target), exist_ok=True)
            with z.open(m) as src, open(target + ".tmp", "wb") as dst:
                shutil.copyfileobj(src, dst)
            os.replace(target + ".tmp", target)
            names.append(rel)
    return names


def download_pcpnet(data_dir, url=PCPNET_URL, zip_path=None, sha256=None, keep_zip=True, timeout=20.0,
                    show_progress=True):
    """Fetch (or take `zip_path`), check and unpack the official PCPNet clouds into data_dir."""
    if zip_path is not None and not os.path.isfile(zip_path):
        raise FileNotFoundError(f"{zip_path}: no such file")
    created = not os.path.isdir(data_dir)
    os.makedirs(data_dir, exist_ok=True)
    if zip_path is None:
        zip_path = os.path.join(data_dir, "pclouds.zip")
        if not os.path.isfile(zip_path):
            try:
                download(url, zip_path, timeout=timeout, show_progress=show_progress)
            except BaseException:  # a failed fetch leaves no empty folder behind
                if created and not os.listdir(data_dir):
                    os.rmdir(data_dir)
                raise
    check_zip(zip_path, sha256)
    names = unpack(zip_path, data_dir)
    if not keep_zip and os.path.dirname(os.path.abspath(zip_path)) == os.path.abspath(data_dir):
        os.remove(zip_path)
    return names
