// A small URDF reader: links, joints (origin, axis, limits) and the tree. Enough for forward
// kinematics of a serial arm with fixed tool links; visuals are read when the file has them.

const nums = (s, n) => {
  const v = (s || '').trim().split(/\s+/).filter(Boolean).map(Number);
  while (v.length < n) v.push(0);
  return v.slice(0, n);
};

export function parseUrdf(text) {
  const doc = new DOMParser().parseFromString(text, 'application/xml');
  const err = doc.querySelector('parsererror');
  if (err) throw new Error('the URDF is not well-formed XML');
  const robot = doc.documentElement;
  const links = new Map();
  for (const l of robot.querySelectorAll(':scope > link')) {
    const visuals = [];
    for (const v of l.querySelectorAll(':scope > visual')) {
      const o = v.querySelector('origin');
      const mesh = v.querySelector('geometry > mesh');
      visuals.push({
        xyz: nums(o && o.getAttribute('xyz'), 3),
        rpy: nums(o && o.getAttribute('rpy'), 3),
        mesh: mesh ? mesh.getAttribute('filename') : null,
      });
    }
    links.set(l.getAttribute('name'), { name: l.getAttribute('name'), visuals });
  }
  const joints = [];
  for (const j of robot.querySelectorAll(':scope > joint')) {
    const o = j.querySelector('origin');
    const a = j.querySelector('axis');
    const lim = j.querySelector('limit');
    joints.push({
      name: j.getAttribute('name'),
      type: j.getAttribute('type'),
      parent: j.querySelector('parent').getAttribute('link'),
      child: j.querySelector('child').getAttribute('link'),
      xyz: nums(o && o.getAttribute('xyz'), 3),
      rpy: nums(o && o.getAttribute('rpy'), 3),
      axis: a ? nums(a.getAttribute('xyz'), 3) : [1, 0, 0],
      lower: lim ? Number(lim.getAttribute('lower')) : null,
      upper: lim ? Number(lim.getAttribute('upper')) : null,
    });
  }
  const children = new Set(joints.map((j) => j.child));
  const roots = [...links.keys()].filter((n) => !children.has(n));
  if (roots.length !== 1) throw new Error(`the URDF has ${roots.length} root links`);
  return { name: robot.getAttribute('name'), links, joints, root: roots[0] };
}
