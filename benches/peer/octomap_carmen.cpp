// Peer benchmark: OctoMap (Debian liboctomap-dev 1.9.7) on a CARMEN text log.
//
// Usage: octomap_carmen LOG.log|- RESOLUTION [REPEAT]
//   LOG.log  a CARMEN text log, or "-" for stdin (e.g. `zcat log.gz | octomap_carmen - 0.05`)
//   REPEAT   timed repetitions, each on a fresh OcTree(RESOLUTION); the median is reported (default 5)
//
// Only `FLASER n r1..rn x y theta odom_x odom_y odom_theta ...` lines are used; every other line is
// ignored. `x y theta` is the laser pose (the corrected pose in the gfs-corrected logs). Beam i is at
// theta - pi/2 + i*step, step = pi/(n-1) for odd n and pi/n for even n (the CARMEN/GMapping
// convention fieldmap uses too). "Hits only": readings >= 81.8 m (the SICK no-return code 81.83 in
// these logs) or <= 0 are skipped, so only returns are inserted, each as one ray from the laser
// origin to its endpoint (free cells along it, the end cell occupied).
//
// Whole log is parsed into memory and each scan's world-frame Pointcloud (z = 0) is built before
// timing; only the loop of insertPointCloud calls is timed (std::chrono::steady_clock).
//
// The call timed, per scan (OccupancyOcTreeBase.h, 1.9.7):
//   virtual void insertPointCloud(const Pointcloud& scan, const octomap::point3d& sensor_origin,
//                                 double maxrange=-1., bool lazy_eval = false, bool discretize = false);
// used as   tree.insertPointCloud(cloud, origin, -1.0, false, true);
// With discretize=true it calls computeDiscreteUpdate() (endpoints deduplicated to their voxel
// centres, then computeUpdate) and then updateNode() once per key of the two KeySets.
//
// Cell updates are counted exactly, in a separate untimed pass, as the sizes of the KeySets OctoMap
// computes per scan:
//   tree.computeUpdate(cloud, origin, free_cells, occupied_cells, -1.0)          -> cell_updates
//       (what insertPointCloud(..., discretize=false) would update)
//   tree.computeDiscreteUpdate(cloud, origin, free_cells, occupied_cells, -1.0)  -> cell_updates_discrete
//       (what the timed insertPointCloud(..., discretize=true) actually updates: updateNode calls)
// Both KeySets are per scan, so a voxel crossed by many rays of one scan counts once. For comparison
// with per-ray traversal counts we also sum, per inserted point, computeRayKeys(origin, end).size()+1
// (free keys of the ray + its end voxel) -> ray_cells: the cells a ray-by-ray traversal visits.
//
// Built without -fopenmp: Debian's liboctomap is not linked to libgomp and the templates from the
// headers are compiled serially here, so this is single-threaded OctoMap.

#include <octomap/octomap.h>
#include <octomap/OcTree.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iostream>
#include <iterator>
#include <sstream>
#include <string>
#include <vector>

namespace {

constexpr double kNoReturn = 81.8;  // readings >= this are "no return" (81.83 in these logs)

struct Scan {
  double x, y, theta;
  std::vector<float> ranges;
  int n;
};

std::string read_all(const char* path) {
  if (std::strcmp(path, "-") == 0) {
    std::ios::sync_with_stdio(false);
    return std::string(std::istreambuf_iterator<char>(std::cin), std::istreambuf_iterator<char>());
  }
  std::ifstream f(path, std::ios::binary);
  if (!f) {
    std::fprintf(stderr, "octomap_carmen: cannot open %s\n", path);
    std::exit(2);
  }
  std::ostringstream ss;
  ss << f.rdbuf();
  return ss.str();
}

// Parses FLASER lines of `text`; returns false on a malformed FLASER line.
bool parse(const std::string& text, std::vector<Scan>& scans, size_t& bad) {
  const char* p = text.data();
  const char* end = p + text.size();
  bad = 0;
  while (p < end) {
    const char* eol = static_cast<const char*>(std::memchr(p, '\n', end - p));
    if (!eol) eol = end;
    std::string line(p, eol);  // copy: strtod needs a terminated buffer
    p = eol + 1;
    const char* s = line.c_str();
    while (*s == ' ' || *s == '\t') ++s;
    if (std::strncmp(s, "FLASER", 6) != 0 || (s[6] != ' ' && s[6] != '\t')) continue;
    s += 6;
    char* e;
    long n = std::strtol(s, &e, 10);
    if (e == s || n <= 0 || n > 100000) { ++bad; continue; }
    s = e;
    Scan sc;
    sc.n = static_cast<int>(n);
    sc.ranges.resize(n);
    bool ok = true;
    for (long i = 0; i < n && ok; ++i) {
      double r = std::strtod(s, &e);
      if (e == s) ok = false;
      sc.ranges[i] = static_cast<float>(r);
      s = e;
    }
    double pose[3];
    for (int k = 0; k < 3 && ok; ++k) {
      pose[k] = std::strtod(s, &e);
      if (e == s) ok = false;
      s = e;
    }
    if (!ok) { ++bad; continue; }
    sc.x = pose[0];
    sc.y = pose[1];
    sc.theta = pose[2];
    scans.push_back(std::move(sc));
  }
  return true;
}

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  size_t m = v.size() / 2;
  return v.size() % 2 ? v[m] : 0.5 * (v[m - 1] + v[m]);
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 3 || argc > 4) {
    std::fprintf(stderr, "usage: %s LOG.log|- RESOLUTION [REPEAT]\n", argv[0]);
    return 2;
  }
  const double res = std::atof(argv[2]);
  const int repeat = argc == 4 ? std::atoi(argv[3]) : 5;
  if (!(res > 0) || repeat < 1) {
    std::fprintf(stderr, "octomap_carmen: RESOLUTION must be > 0 and REPEAT >= 1\n");
    return 2;
  }

  std::vector<Scan> scans;
  size_t bad = 0;
  {
    std::string text = read_all(argv[1]);
    parse(text, scans, bad);
  }
  if (scans.empty()) {
    std::fprintf(stderr, "octomap_carmen: no FLASER lines in %s\n", argv[1]);
    return 1;
  }

  // World-frame endpoints (z = 0) and origins, built before timing.
  std::vector<octomap::Pointcloud> clouds(scans.size());
  std::vector<octomap::point3d> origins(scans.size());
  size_t beams_total = 0, points = 0;
  for (size_t k = 0; k < scans.size(); ++k) {
    const Scan& sc = scans[k];
    const double step = sc.n <= 1 ? 0.0 : (sc.n % 2 ? M_PI / (sc.n - 1) : M_PI / sc.n);
    origins[k] = octomap::point3d(static_cast<float>(sc.x), static_cast<float>(sc.y), 0.0f);
    clouds[k].reserve(sc.n);
    for (int i = 0; i < sc.n; ++i) {
      const double r = sc.ranges[i];
      ++beams_total;
      if (!(r > 0.0) || r >= kNoReturn) continue;
      const double a = sc.theta - M_PI / 2 + i * step;
      clouds[k].push_back(static_cast<float>(sc.x + r * std::cos(a)),
                          static_cast<float>(sc.y + r * std::sin(a)), 0.0f);
      ++points;
    }
  }
  scans.clear();
  scans.shrink_to_fit();

  // Timed: insertion only, REPEAT times on a fresh tree each.
  std::vector<double> secs;
  size_t leafs = 0, mem = 0;
  for (int rep = 0; rep < repeat; ++rep) {
    octomap::OcTree tree(res);
    auto t0 = std::chrono::steady_clock::now();
    for (size_t k = 0; k < clouds.size(); ++k)
      tree.insertPointCloud(clouds[k], origins[k], -1.0 /*maxrange*/, false /*lazy_eval*/,
                            true /*discretize*/);
    auto t1 = std::chrono::steady_clock::now();
    secs.push_back(std::chrono::duration<double>(t1 - t0).count());
    leafs = tree.getNumLeafNodes();
    mem = tree.memoryUsage();
  }
  const double sec = median(secs);

  // Untimed: exact counts of the keys OctoMap updates.
  size_t cell_updates = 0, free_n = 0, occ_n = 0;
  size_t cell_updates_discrete = 0, ray_cells = 0;
  double discrete_update_s = 0.0;  // one pass of computeDiscreteUpdate alone (ray casting + KeySets)
  {
    octomap::OcTree tree(res);
    octomap::KeyRay ray;
    for (size_t k = 0; k < clouds.size(); ++k) {
      octomap::KeySet free_cells, occupied_cells;
      tree.computeUpdate(clouds[k], origins[k], free_cells, occupied_cells, -1.0);
      free_n += free_cells.size();
      occ_n += occupied_cells.size();
      cell_updates += free_cells.size() + occupied_cells.size();
      free_cells.clear();
      occupied_cells.clear();
      auto t0 = std::chrono::steady_clock::now();
      tree.computeDiscreteUpdate(clouds[k], origins[k], free_cells, occupied_cells, -1.0);
      discrete_update_s +=
          std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      cell_updates_discrete += free_cells.size() + occupied_cells.size();
      for (size_t i = 0; i < clouds[k].size(); ++i)
        if (tree.computeRayKeys(origins[k], clouds[k][i], ray)) ray_cells += ray.size() + 1;
    }
  }

  std::printf("octomap_carmen: OctoMap OcTree, resolution %g m, repeat %d, "
              "insertPointCloud(cloud, origin, maxrange=-1, lazy_eval=false, discretize=true)\n",
              res, repeat);
  if (bad) std::printf("malformed_flaser_lines %zu\n", bad);
  std::printf("scans %zu\n", clouds.size());
  std::printf("beams_total %zu\n", beams_total);
  std::printf("points %zu\n", points);
  std::printf("times_s");
  for (double s : secs) std::printf(" %.4f", s);
  std::printf("\n");
  std::printf("seconds %.6f\n", sec);
  std::printf("scans_per_s %.1f\n", clouds.size() / sec);
  std::printf("points_per_s %.4g\n", points / sec);
  std::printf("cell_updates %zu (computeUpdate: free %zu + occupied %zu, per-scan KeySets)\n",
              cell_updates, free_n, occ_n);
  std::printf("cell_updates_discrete %zu (computeDiscreteUpdate: the updateNode calls actually timed)\n",
              cell_updates_discrete);
  std::printf("ray_cells %zu (sum over points of computeRayKeys size + 1; %.1f per point)\n",
              ray_cells, points ? double(ray_cells) / points : 0.0);
  std::printf("cell_updates_per_s %.4g\n", cell_updates / sec);
  std::printf("cell_updates_discrete_per_s %.4g\n", cell_updates_discrete / sec);
  std::printf("ray_cells_per_s %.4g\n", ray_cells / sec);
  std::printf("compute_discrete_update_s %.4f (one untimed-pass run of computeDiscreteUpdate alone: "
              "%.0f%% of the median insertion time; the rest is updateNode on the octree)\n",
              discrete_update_s, 100.0 * discrete_update_s / sec);
  std::printf("leafs %zu\n", leafs);
  std::printf("tree_memory_bytes %zu\n", mem);
  return 0;
}
