# The comix image: FROM scratch, no shell, no package manager. deploy/build-image.sh fills the
# build context's rootfs/ with the host-built (glibc, dynamically linked) `comix` binary with
# its symbols stripped, the shared libraries `ldd` lists for it, and configs/; nothing is
# pulled from a registry. Build it with `bash deploy/build-image.sh` (not `docker build` on
# the repository: the context is prepared by the script).
FROM scratch
COPY rootfs/ /
WORKDIR /
# RUST_LOG is read at start-up (default: info for the comix crates); override per service.
ENTRYPOINT ["/usr/local/bin/comix"]
CMD ["--help"]
